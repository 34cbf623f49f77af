# No denoising: farthest point sampling to 256 points.
model:
  denoiser:
    class_path: equiform.stages.FarthestPointSampler
    init_args:
      num_points: 256
