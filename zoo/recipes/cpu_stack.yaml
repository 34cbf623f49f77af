# The stack_d1 entries' recipe (zoo v2), merged after zoo/recipes/cpu.yaml: 8,000 optimizer steps
# (12 epochs of the 200 demonstrations at batch 32, as the entries' metrics.json record) at a peak
# learning rate of 3e-4 with the cosine over those 8,000 steps, and a kept checkpoint (one point of
# the learning curve) every 2,000 steps. The rate is the recipe study's finding (docs/recipe.md,
# zoo/recipes/study_stack_d1.yaml): on one 40,000-step cosine, lr 3e-4 solved 11, 16, 16, 17 of 20
# clean initial states at 2,000-8,000 steps where the paper's 8e-5 (zoo v1's rate) solved 4 and 6
# of 20 at 2,000 and 4,000; v1 (8,000 steps at 8e-5) ended at 19/50 for stack_d1/full, most
# failures being grasps. Every stack_d1 entry uses this file, so they still share one recipe.
trainer:
  max_steps: 8000
  val_check_interval: 2000
model:
  lr: 3.0e-4
