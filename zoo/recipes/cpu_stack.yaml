# The stack_d1 entries' step budget, merged after zoo/recipes/cpu.yaml: 8,000 optimizer steps
# (12 epochs of the 200 demonstrations at batch 32, as the entries' metrics.json record) instead
# of lift's 4,000. Measured here at 4,000 steps,
# stack_d1/dp3 reached a validation action error of 2.75 cm (still falling: 4.91, 3.62, 3.03, 2.75 cm
# at 1k-4k steps) and solved 2/50 episodes, failing to grasp the 4 cm cube in 43 of them; lift/dp3 at
# 4,000 steps had 0.82 cm and 50/50. Every stack_d1 entry uses this file, so they still share one recipe.
trainer:
  max_steps: 8000
