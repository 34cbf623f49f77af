# Two CPU processes with DDP (gloo); the same pattern scales to GPUs and nodes.
trainer:
  accelerator: cpu
  devices: 2
  strategy: ddp
