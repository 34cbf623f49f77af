# One GPU with bf16 autocast.
trainer:
  accelerator: gpu
  devices: 1
  precision: bf16-mixed
