# Canonical Policy + the equivariant contrastive loss.
model:
  encoder: {class_path: equiform.stages.PaperVNCanonicalEncoder, init_args: {group: SO3}}
  denoiser: {class_path: equiform.stages.FarthestPointSampler, init_args: {num_points: 256}}
  contrastive: {class_path: equiform.stages.EquivariantContrastive, init_args: {temperature: 0.1, weight: 0.1}}
