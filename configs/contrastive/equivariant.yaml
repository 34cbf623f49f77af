# Equivariant contrastive stage (paper §IV-C): tau = 0.1, weight 0.1, 10% crop/dropout/insertion.
model:
  contrastive:
    class_path: equiform.stages.EquivariantContrastive
    init_args:
      temperature: 0.1
      weight: 0.1
      jitter_std: 0.03
      crop: 0.1
      dropout: 0.1
      insert: 0.1
