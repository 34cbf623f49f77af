# DP3 baseline: MLP point encoder in the world frame (not equivariant), FPS, no contrastive loss.
model:
  encoder: {class_path: equiform.stages.MLPPointEncoder}
  denoiser: {class_path: equiform.stages.FarthestPointSampler}
  contrastive: null
