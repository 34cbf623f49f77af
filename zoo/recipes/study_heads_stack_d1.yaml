# The flow-matching head's controlled experiment (`equiform experiment recipe --study
# zoo/recipes/study_heads_stack_d1.yaml`; docs/recipe.md): stack_d1/full-flow's zoo v2 recipe
# (zoo/recipes/entries.yaml; lr 3e-4, an 8,000-step cosine), trained for its first 2,000 steps
# (the same schedule: --model.lr_schedule_steps=8000), with one change per setting; the DDIM
# point it is compared with is stack_d1/full's learning curve at 2,000 steps (the same recipe,
# seed and steps, the DDIM head). It ran on zoo v2's first recipe, the 200 demonstrations; the
# recipe now trains on 400 (zoo/recipes/cpu_stack.yaml), so each setting names its data.
entry: stack_d1/full-flow
curve_episodes: 20
settings:
  # the entry's head: velocity prediction (x_1 - x_0), MSE, 10 Euler steps (configs/head/flow.yaml)
  velocity: [--data.path=data/stack_d1.zarr, --data.n_demo=200, --data.recipe.init_args.episodes=200, --trainer.max_steps=2000, --model.lr_schedule_steps=8000]
  # the DDIM head's parametrization: the network predicts the data end x̂_1, L1, clamped at every
  # step (configs/head/flow_sample.yaml)
  sample: [--config=configs/head/flow_sample.yaml, --data.path=data/stack_d1.zarr, --data.n_demo=200, --data.recipe.init_args.episodes=200, --trainer.max_steps=2000, --model.lr_schedule_steps=8000]
