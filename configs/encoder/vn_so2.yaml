# The authors' encoder keeping only the yaw about +z (the behaviour of their released code).
model:
  encoder:
    class_path: equiform.stages.PaperVNCanonicalEncoder
    init_args:
      group: SO2
