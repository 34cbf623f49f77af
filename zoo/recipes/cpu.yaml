# The CPU recipe of the shipped zoo weights: one entry trains in about 2 hours on a 2-core x86 CPU.
# Merged after the task config and the ablation overlay, e.g.
#   equiform zoo train stack_d1/full --config zoo/stack_d1.yaml --config configs/ablation/full.yaml \
#       --config zoo/recipes/cpu.yaml --model.encoder.init_args.point_bf16=true
# What differs from the paper recipe (zoo/stack_d1.yaml): a 2.9 M-parameter U-Net [48, 96, 192]
# instead of 66.7 M (the weight file stays under 20 MB), 100 demonstrations, batch 32, a fixed
# number of optimizer steps with a shorter warm-up. Everything else (denoiser, encoder, contrastive
# settings, DDIM schedule, optimizer, EMA) is the paper's. `point_bf16` (VN entries) runs the
# aggregation encoder in bf16 while training: 2.9x faster where the CPU has AMX/AVX512-BF16.
trainer:
  max_epochs: null
  max_steps: 4000
  check_val_every_n_epoch: null
  val_check_interval: 1000
  log_every_n_steps: 50
model:
  head:
    init_args:
      noise_net:
        class_path: equiform.stages.ConditionalUnet1D
        init_args:
          down_dims: [48, 96, 192]
  warmup_steps: 200
data:
  batch_size: 32
  n_demo: 100
  generate_if_missing: 100
  val_ratio: 0.05
