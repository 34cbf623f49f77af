# The authors' released order: k = 11, FPS between the steps, unoriented normal averaging.
model:
  denoiser:
    class_path: equiform.stages.GeometricDenoiser
    init_args:
      k: 11
      variant: official
