# The flow-matching head's controlled experiment (`equiform experiment recipe --study
# zoo/recipes/study_heads_stack_d1.yaml`; docs/recipe.md): stack_d1/full-flow's zoo v2 recipe
# (zoo/recipes/entries.yaml; lr 3e-4, an 8,000-step cosine), trained for its first 2,000 steps
# (the same schedule: --model.lr_schedule_steps=8000), with one change per setting; the DDIM
# point it is compared with is stack_d1/full's learning curve at 2,000 steps (the same recipe,
# seed and steps, the DDIM head).
entry: stack_d1/full-flow
curve_episodes: 20
settings:
  # the entry's head: velocity prediction (x_1 - x_0), MSE, 10 Euler steps (configs/head/flow.yaml)
  velocity: [--trainer.max_steps=2000, --model.lr_schedule_steps=8000]
  # the DDIM head's parametrization: the network predicts the data end x̂_1, L1, clamped at every
  # step (configs/head/flow_sample.yaml)
  sample: [--config=configs/head/flow_sample.yaml, --trainer.max_steps=2000, --model.lr_schedule_steps=8000]
