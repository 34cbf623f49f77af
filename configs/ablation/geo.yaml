# Canonical Policy + the geometric denoiser.
model:
  encoder: {class_path: equiform.stages.PaperVNCanonicalEncoder}
  denoiser: {class_path: equiform.stages.GeometricDenoiser, init_args: {k: 16}}
  contrastive: null
