model:
  denoiser:
    class_path: equiform.stages.FarthestPointSampler
    init_args:
      num_points: 128
  encoder:
    class_path: equiform.stages.VNCanonicalEncoder
    init_args:
      group: SO3
      channels: 24
      frame_hidden: [48, 24]
  contrastive: null
  head:
    class_path: equiform.stages.DDIMHead
    init_args:
      noise_net:
        class_path: equiform.stages.ConditionalUnet1D
        init_args:
          down_dims: [64, 128, 256]
  lr: 3.0e-4
  warmup_steps: 100
data:
  batch_size: 32
  num_workers: 0
  in_memory: true
  val_ratio: 0.1
  n_demo: null
  recipe: null
trainer:
  max_steps: 800
  check_val_every_n_epoch: 1000
  enable_progress_bar: false
