# The CPU recipe of the shipped zoo weights, sized so that one entry trains in about an hour on a
# 2-core x86 CPU: measured on this project's 2-core machine, a VN entry (lift/full) takes 0.72 s per
# step with both cores to itself (1.03 s on one thread), the DP3 entries ~0.2-0.3 s. Merged after the task
# config and the ablation overlay; zoo/recipes/entries.yaml lists every entry's configs, e.g.
#   equiform zoo train stack_d1/full   # = zoo/stack_d1.yaml + configs/ablation/full.yaml
#                                      #   + zoo/recipes/cpu.yaml + configs/encoder/vn_small.yaml
# What differs from the paper recipe (zoo/stack_d1.yaml): a 2.9 M-parameter U-Net [48, 96, 192]
# instead of 66.7 M (the weight file stays under 20 MB), batch 32 instead of 128, 4,000 optimizer
# steps with a 200-step warm-up instead of 250 epochs, and (in entries.yaml) the small VN encoder
# for the VN entries. The data (the task config's 200 scripted demonstrations, generator seed 0),
# denoiser, contrastive settings, DDIM schedule, optimizer and EMA are the paper's.
trainer:
  max_epochs: null
  max_steps: 4000
  check_val_every_n_epoch: null
  val_check_interval: 1000
  log_every_n_steps: 50
checkpoint:
  save_top_k: -1  # keep the checkpoint of every validation (every 1,000 steps): the learning curve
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
  val_ratio: 0.05
