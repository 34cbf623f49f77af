# The paper's geometric denoiser (Algorithm 1): normal step, tangent step, then FPS to 256.
model:
  denoiser:
    class_path: equiform.stages.GeometricDenoiser
    init_args:
      k: 16  # num_points 256 and variant paper are the defaults
