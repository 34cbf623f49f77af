# lightning.pytorch==2.6.6
seed_everything: 42
trainer:
  accelerator: auto
  strategy: auto
  devices: auto
  num_nodes: 1
  precision: null
  logger: null
  callbacks: null
  fast_dev_run: false
  max_epochs: null
  min_epochs: null
  max_steps: 4000
  min_steps: null
  max_time: null
  limit_train_batches: null
  limit_val_batches: null
  limit_test_batches: null
  limit_predict_batches: null
  overfit_batches: 0.0
  val_check_interval: 1000
  check_val_every_n_epoch: null
  num_sanity_val_steps: null
  log_every_n_steps: 50
  enable_checkpointing: null
  enable_progress_bar: null
  enable_model_summary: null
  accumulate_grad_batches: 1
  gradient_clip_val: null
  gradient_clip_algorithm: null
  deterministic: null
  benchmark: null
  inference_mode: true
  use_distributed_sampler: true
  profiler: null
  detect_anomaly: false
  barebones: false
  plugins: null
  sync_batchnorm: false
  reload_dataloaders_every_n_epochs: 0
  default_root_dir: outputs/zoo/lift/dp3
  enable_autolog_hparams: true
  model_registry: null
model:
  encoder:
    class_path: equiform.stages.MLPPointEncoder
    init_args:
      point_channels:
      - 64
      - 128
      - 256
      point_out_dim: 64
      state_channels:
      - 64
      - 64
      use_layernorm: true
  head:
    class_path: equiform.stages.DDIMHead
    init_args:
      noise_net:
        class_path: equiform.stages.ConditionalUnet1D
        init_args:
          action_dim: null
          cond_dim: null
          down_dims:
          - 48
          - 96
          - 192
          kernel_size: 5
          n_groups: 8
          step_embed_dim: 128
      num_train_timesteps: 100
      beta_schedule: squaredcos_cap_v2
      prediction_type: sample
      num_inference_steps: 10
      eta: 0.0
      clip_sample: true
      set_alpha_to_one: true
      loss_type: l1
      use_clipped_model_output: false
  denoiser:
    class_path: equiform.stages.FarthestPointSampler
    init_args:
      num_points: 256
      outlier_ratio: null
      outlier_k: 4
  contrastive: null
  augmentation: null
  reference_step: oldest
  lr: 8.0e-05
  betas:
  - 0.95
  - 0.999
  weight_decay: 1.0e-06
  warmup_steps: 200
  lr_schedule: cosine
  lr_schedule_steps: null
  ema: true
  ema_power: 0.75
  ema_max_decay: 0.9999
  normalizer_windows: 512
  init_from: null
  observed_cloud: null
data:
  path: data/lift.zarr
  schema: mimicgen
  horizon: 16
  n_obs_steps: 2
  n_action_steps: 8
  batch_size: 32
  num_workers: 2
  val_ratio: 0.05
  seed: 42
  n_demo: 200
  in_memory: false
  validate_finite: true
  check_rotation_convention: true
  pin_memory: false
  persistent_workers: true
  recipe:
    class_path: equiform.sim.SimulatedDemos
    init_args:
      task: lift
      episodes: 200
      workers: 2
      seed: 0
      cloud_backend: raycast
  denoise_cache: auto
checkpoint:
  last_every_n_train_steps: null
  last_every_minutes: 10.0
  handle_signals: true
  filename: epoch{epoch}-step{step}
  monitor: null
  verbose: false
  save_last: true
  save_top_k: -1
  save_on_exception: false
  save_weights_only: false
  mode: min
  auto_insert_metric_name: false
  every_n_train_steps: null
  train_time_interval: null
  every_n_epochs: null
  save_on_train_epoch_end: false
  enable_version_counter: true
ckpt_path: auto
weights_only: null
