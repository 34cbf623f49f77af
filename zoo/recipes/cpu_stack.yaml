# The stack_d1 entries' recipe (zoo v2), merged after zoo/recipes/cpu.yaml: 400 scripted
# demonstrations (twice the paper's 200; data/stack_d1_400.zarr, simulated on the first run, ~15
# minutes with 2 workers, its first 200 episodes those of data/stack_d1.zarr) for 16,000 optimizer
# steps (~14 epochs of the 400 at batch 32, as the entries' kept checkpoints name them) at a peak
# learning rate of 3e-4 with the cosine over those 16,000 steps, and a kept checkpoint (one point
# of the learning curve) every 2,000 steps. Both are the recipe study's findings (docs/recipe.md):
# lr 3e-4 against the paper's 8e-5 (zoo/recipes/study_stack_d1.yaml), and this data and budget
# (zoo/recipes/study_stack_d1_data.yaml, setting demos400-16k): 39, 42, 43 of 50 clean at 12,000,
# 14,000 and 16,000 steps, a plateau, where the 200 demonstrations for 8,000 steps (zoo v2's first
# recipe) flattened at 35 of 50. Every stack_d1 entry uses this file, so they still share one recipe.
trainer:
  max_steps: 16000
  val_check_interval: 2000
model:
  lr: 3.0e-4
data:
  path: data/stack_d1_400.zarr
  n_demo: 400
  recipe:
    init_args:
      episodes: 400
