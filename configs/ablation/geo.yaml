# Canonical Policy + the geometric denoiser.
model:
  encoder: {class_path: equiform.stages.PaperVNCanonicalEncoder, init_args: {group: SO3}}
  denoiser: {class_path: equiform.stages.GeometricDenoiser, init_args: {k: 16, num_points: 256, variant: paper}}
  contrastive: null
