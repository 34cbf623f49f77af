# Vector-Neuron canonicalizer, full SO(3) (FACTS §1 sizes: k = 10, 48 channels, 4 blocks).
model:
  encoder:
    class_path: equiform.stages.VNCanonicalEncoder
    init_args:
      group: SO3
      channels: 48
      k: 10
      num_blocks: 4
      frame_hidden: [480, 240]
