# EquiForm: geometric denoiser + VN canonicalizer + equivariant contrastive loss.
model:
  encoder: {class_path: equiform.stages.PaperVNCanonicalEncoder}
  denoiser: {class_path: equiform.stages.GeometricDenoiser, init_args: {k: 16}}
  contrastive: {class_path: equiform.stages.EquivariantContrastive}
