# No denoising: farthest point sampling to 256 points.
model:
  denoiser:
    class_path: equiform.stages.FarthestPointSampler  # num_points: 256
