# Two-arm handover (equiform/sim/two_arm.py: two Pandas side by side, RoboTwin-like head + wrist
# cameras; the left arm picks up a 4 x 24 x 4 cm block and hands it to the right arm, RoboTwin's
# Handover Block kind): EquiForm with the paper's settings on the `robotwin` store layout (two arms,
# 20-D absolute actions), the same pipeline as zoo/two_arm_lift.yaml. Pipeline: geometric denoiser
# 1024 -> 256 points, Vector-Neuron SO(3) canonicalizer (one frame for both arms' poses and
# actions), equivariant contrastive loss (training only), DDIM head on a ConditionalUnet1D
# [256, 512, 1024]. The paper's RoboTwin budget: 50 demonstrations, 200 epochs.
#   equiform fit --config zoo/two_arm_handover.yaml
#   equiform eval --checkpoint outputs/two_arm_handover/checkpoints/last.ckpt --task two_arm_handover --episodes 50
seed_everything: 42
trainer:
  max_epochs: 200
  default_root_dir: outputs/two_arm_handover
  log_every_n_steps: 20
  check_val_every_n_epoch: 10
model:
  denoiser:
    class_path: equiform.stages.GeometricDenoiser
    init_args: {k: 16}  # then FPS to 256 points (the defaults: num_points 256, variant paper)
  encoder:  # the authors' architecture; the small one is configs/encoder/vn_small.yaml
    class_path: equiform.stages.PaperVNCanonicalEncoder  # SO(3) (group: SO3, the default)
  contrastive:
    class_path: equiform.stages.EquivariantContrastive  # the defaults are the paper's (tau 0.1, weight 0.1)
  head:
    class_path: equiform.stages.DDIMHead
    init_args:
      noise_net:
        class_path: equiform.stages.ConditionalUnet1D
        init_args:
          down_dims: [256, 512, 1024]  # 66.7 M parameters (kernel 5, 8 groups: the defaults)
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
  path: data/two_arm_handover.zarr
  schema: robotwin  # left/right_endpose (xyz + quaternion wxyz), left/right_gripper (opening), action (T, 20)
  horizon: 16
  n_obs_steps: 2
  n_action_steps: 8
  batch_size: 128
  num_workers: 2
  n_demo: 50
  val_ratio: 0.02
  seed: 42
  # a fresh machine has no dataset: simulate 50 scripted demonstrations
  # (`equiform data generate two_arm_handover --episodes 50 --out data/two_arm_handover.zarr --workers 2`)
  recipe:
    class_path: equiform.sim.SimulatedDemos
    init_args: {task: two_arm_handover, episodes: 50, workers: 2}
