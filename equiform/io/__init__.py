"""Files: one atomic write, pickle-free weights (safetensors) and safe checkpoint reading, the entry
folder format. Knows no model class: whatever it loads is handed to the layer that asked."""
