# Vector-Neuron canonicalizer keeping only the yaw about +z (the authors' released behaviour).
model:
  encoder:
    class_path: equiform.stages.VNCanonicalEncoder
    init_args:
      group: SO2
