# DP3 baseline: MLP point encoder in the world frame (not equivariant), FPS, no contrastive loss.
model:
  encoder: {class_path: equiform.stages.MLPPointEncoder}
  denoiser: {class_path: equiform.stages.FarthestPointSampler, init_args: {num_points: 256}}
  contrastive: null
