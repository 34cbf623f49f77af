# The zoo v2 recipe study of stack_d1/full (`equiform experiment recipe --study zoo/recipes/study_stack_d1.yaml`):
# every setting starts from the entry's recipe (zoo/recipes/entries.yaml) and keeps a checkpoint
# every 2,000 steps; each kept checkpoint is evaluated clean on curve_episodes initial states.
# The write-up: docs/recipe.md. It was measured on the 200-demonstration store (zoo v2's first
# recipe); the recipe now trains on 400 (zoo/recipes/cpu_stack.yaml), so every setting names its data.
entry: stack_d1/full
curve_episodes: 20
settings:
  # zoo v1's (the paper's) learning rate over a 40,000-step cosine (~64 epochs of the 200 demonstrations)
  lr8e-5: [--data.path=data/stack_d1.zarr, --data.n_demo=200, --data.recipe.init_args.episodes=200, --trainer.max_steps=40000, --trainer.val_check_interval=2000, --model.lr=8.0e-5]
  # the same 40,000-step schedule at 3.75x the learning rate (trained first to 4,000 steps with
  # --trainer.max_steps=4000 --model.lr_schedule_steps=40000: the same schedule, then resumed)
  lr3e-4: [--data.path=data/stack_d1.zarr, --data.n_demo=200, --data.recipe.init_args.episodes=200, --trainer.max_steps=40000, --trainer.val_check_interval=2000, --model.lr=3.0e-4]
# lr 3e-4 with the cosine over 8,000 steps on the 200 demonstrations was zoo v2's first recipe: its
# curve was stack_d1/full's own (50 states per point; docs/recipe.md, "The six entries on this recipe").
