# Stack D1 (MimicGen variant, robosuite): the paper's training settings (FACTS §1).
# Pipeline: FPS 1024 -> 256 points, DP3 MLP encoder (identity frame), DDIM head on a
# ConditionalUnet1D [256, 512, 1024]. The EquiForm stages swap in with configs/ablation/*.yaml.
#   equiform fit --config zoo/stack_d1.yaml
seed_everything: 42
trainer:
  max_epochs: 250
  default_root_dir: outputs/stack_d1
  log_every_n_steps: 20
  check_val_every_n_epoch: 10
model:
  denoiser:
    class_path: equiform.stages.FarthestPointSampler
    init_args:
      num_points: 256
  encoder:
    class_path: equiform.stages.MLPPointEncoder
    init_args:
      point_channels: [64, 128, 256]
      point_out_dim: 64
      state_channels: [64, 64]
  head:
    class_path: equiform.stages.DDIMHead
    init_args:
      noise_net:
        class_path: equiform.stages.ConditionalUnet1D
        init_args:
          down_dims: [256, 512, 1024]
          kernel_size: 5
          n_groups: 8
          step_embed_dim: 128
      num_train_timesteps: 100
      beta_schedule: squaredcos_cap_v2
      prediction_type: sample
      num_inference_steps: 10
      clip_sample: true
      set_alpha_to_one: true
      loss_type: l1
  reference_step: oldest
  lr: 8.0e-05
  betas: [0.95, 0.999]
  weight_decay: 1.0e-06
  warmup_steps: 500
  lr_schedule: cosine
  ema: true
  ema_power: 0.75
  ema_max_decay: 0.9999
data:
  path: data/stack_d1.zarr
  schema: mimicgen
  horizon: 16
  n_obs_steps: 2
  n_action_steps: 8
  batch_size: 128
  num_workers: 2
  n_demo: 200
  val_ratio: 0.02
  seed: 42
