# The quick path on a CPU: EquiForm, small, on Lift, from nothing to an evaluated policy in minutes.
#   equiform fit --config zoo/lift_quick.yaml
#   equiform eval --checkpoint outputs/lift_quick/checkpoints/last.ckpt --task lift --episodes 10 --workers 2
# The same pipeline as zoo/lift.yaml (geometric denoiser, VN canonicalizer, contrastive loss, DDIM),
# smaller everywhere: 30 demonstrations, the small VN encoder, a small U-Net [32, 64, 128], batch 16,
# 1,000 steps at a learning rate of 5e-4 (the paper's 8e-5 is for long runs: at 600 steps it gave a
# 4.2 cm validation action error and 2/10 lifts, 5e-4 gave 2.4 cm and 3/10, 5e-4 for 1,000 steps
# 1.7 cm and 9/10 on this 2-core CPU). The trained zoo entries use zoo/recipes/cpu.yaml instead
# (1-2 h per entry on 2 cores).
seed_everything: 42
trainer:
  max_epochs: null
  max_steps: 1000
  check_val_every_n_epoch: null
  val_check_interval: 1000
  log_every_n_steps: 50
  default_root_dir: outputs/lift_quick
model:
  denoiser:
    class_path: equiform.stages.GeometricDenoiser
    init_args: {k: 16}
  encoder:
    class_path: equiform.stages.VNCanonicalEncoder  # the small VN encoder (configs/encoder/vn_small.yaml)
  contrastive:
    class_path: equiform.stages.EquivariantContrastive
  head:
    class_path: equiform.stages.DDIMHead
    init_args:
      noise_net:
        class_path: equiform.stages.ConditionalUnet1D
        init_args:
          down_dims: [32, 64, 128]
      num_train_timesteps: 100
      beta_schedule: squaredcos_cap_v2
      prediction_type: sample
      num_inference_steps: 10
      clip_sample: true
      set_alpha_to_one: true
      loss_type: l1
  lr: 5.0e-4
  warmup_steps: 50
data:
  path: data/lift_quick.zarr
  batch_size: 16
  num_workers: 0
  val_ratio: 0.1
  recipe:
    class_path: equiform.sim.SimulatedDemos
    init_args: {task: lift, episodes: 30, workers: 2}
