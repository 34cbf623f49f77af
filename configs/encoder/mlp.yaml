# DP3's MLP point encoder: identity frame, not equivariant.
model:
  encoder:
    class_path: equiform.stages.MLPPointEncoder
    init_args:
      point_channels: [64, 128, 256]
      point_out_dim: 64
      state_channels: [64, 64]
