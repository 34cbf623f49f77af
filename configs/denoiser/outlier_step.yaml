# The denoiser's outlier step (equiform/geometry/outliers.py): before Algorithm 1 and FPS, every
# point whose mean distance to its 4 nearest others exceeds 3x the cloud's median of it is replaced
# by a copy of its nearest kept point, so farthest point sampling cannot favour isolated points.
# Measured on Stack D1 frames with --partial 0.1 (benchmarks/outliers_after_sampling.py): see
# benchmarks/RESULTS.md, "Robustness". Merge after a config whose model.denoiser is GeometricDenoiser
# or FarthestPointSampler.
model:
  denoiser:
    init_args:
      outlier_ratio: 3.0
      outlier_k: 4
