# Canonical Policy + the equivariant contrastive loss.
model:
  encoder: {class_path: equiform.stages.PaperVNCanonicalEncoder}
  denoiser: {class_path: equiform.stages.FarthestPointSampler}
  contrastive: {class_path: equiform.stages.EquivariantContrastive}
