# Equivariant contrastive stage (paper §IV-C): tau = 0.1, weight 0.1, 10% crop/dropout/insertion.
model:
  contrastive:
    class_path: equiform.stages.EquivariantContrastive  # its defaults are the paper's
