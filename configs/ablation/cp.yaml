# Canonical Policy: VN canonicalizer, FPS only, no contrastive loss.
model:
  encoder: {class_path: equiform.stages.PaperVNCanonicalEncoder, init_args: {group: SO3}}
  denoiser: {class_path: equiform.stages.FarthestPointSampler, init_args: {num_points: 256}}
  contrastive: null
