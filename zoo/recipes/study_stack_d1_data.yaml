# The second part of the zoo v2 recipe study of stack_d1/full (docs/recipe.md):
#   equiform experiment recipe --study zoo/recipes/study_stack_d1_data.yaml --train --workers 2
# Every setting is zoo v2's first recipe (lr 3e-4, 200 demonstrations, 8,000 steps, a 200-step
# warm-up, batch 32) with one change, each naming that recipe's data and steps where it keeps them,
# because the recipe (zoo/recipes/cpu_stack.yaml) is now this study's demos400-16k. The reference
# point of each comparison is stack_d1/full's learning curve on the first recipe (50 states per
# point; docs/recipe.md). Kept checkpoints are evaluated clean on the first 20 of the card's
# initial states, the same states for every point.
entry: stack_d1/full
curve_episodes: 20
settings:
  # batch size at equal samples (8,000 x 32 = 256,000 windows): the cosine over the shorter run,
  # a kept checkpoint every 64,000 windows as in the reference
  batch64: [--data.path=data/stack_d1.zarr, --data.n_demo=200, --data.recipe.init_args.episodes=200, --data.batch_size=64, --trainer.max_steps=4000, --trainer.val_check_interval=1000]
  batch128: [--data.path=data/stack_d1.zarr, --data.n_demo=200, --data.recipe.init_args.episodes=200, --data.batch_size=128, --trainer.max_steps=2000, --trainer.val_check_interval=500]
  # warm-up
  warmup0: [--data.path=data/stack_d1.zarr, --data.n_demo=200, --data.recipe.init_args.episodes=200, --trainer.max_steps=8000, --model.warmup_steps=0]
  warmup1000: [--data.path=data/stack_d1.zarr, --data.n_demo=200, --data.recipe.init_args.episodes=200, --trainer.max_steps=8000, --model.warmup_steps=1000]
  # demonstrations: the first 100 of the store, and a 400-episode store (simulated on the first run,
  # ~15 minutes with 2 workers; its first 200 episodes are the 200-episode store's)
  demos100: [--data.path=data/stack_d1.zarr, --data.n_demo=100, --data.recipe.init_args.episodes=200, --trainer.max_steps=8000]
  demos400: [--data.path=data/stack_d1_400.zarr, --data.n_demo=400, --data.recipe.init_args.episodes=400, --trainer.max_steps=8000]
  # the 400-episode store for about the recipe's 12 epochs (~14): its 8,000-step curve was still rising
  # on 50 states (docs/recipe.md, "More demonstrations"); the cosine over the 16,000 steps. It became
  # the recipe (zoo/recipes/cpu_stack.yaml): these arguments are now the recipe's own
  demos400-16k: [--data.path=data/stack_d1_400.zarr, --data.n_demo=400, --data.recipe.init_args.episodes=400,
                 --trainer.max_steps=16000]
