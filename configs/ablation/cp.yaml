# Canonical Policy: VN canonicalizer, FPS only, no contrastive loss.
model:
  encoder: {class_path: equiform.stages.PaperVNCanonicalEncoder}
  denoiser: {class_path: equiform.stages.FarthestPointSampler}
  contrastive: null
