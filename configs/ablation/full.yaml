# EquiForm: geometric denoiser + VN canonicalizer + equivariant contrastive loss.
model:
  encoder: {class_path: equiform.stages.PaperVNCanonicalEncoder, init_args: {group: SO3}}
  denoiser: {class_path: equiform.stages.GeometricDenoiser, init_args: {k: 16, num_points: 256, variant: paper}}
  contrastive: {class_path: equiform.stages.EquivariantContrastive, init_args: {temperature: 0.1, weight: 0.1}}
