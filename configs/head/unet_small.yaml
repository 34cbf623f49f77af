# A 5.3 M-parameter noise network for laptops and quick experiments.
model:
  head:
    init_args:
      noise_net:
        class_path: equiform.stages.ConditionalUnet1D
        init_args:
          down_dims: [64, 128, 256]
