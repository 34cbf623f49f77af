# The second part of the zoo v2 recipe study of stack_d1/full (docs/recipe.md):
#   equiform experiment recipe --study zoo/recipes/study_stack_d1_data.yaml --train --workers 2
# Every setting is zoo v2's recipe (lr 3e-4, zoo/recipes/cpu_stack.yaml) with one change; the
# reference point of each comparison is stack_d1/full's own learning curve (same recipe, batch 32,
# 200 demonstrations, 200 warm-up steps; outputs/zoo/stack_d1/full, on its card). Kept checkpoints
# are evaluated clean on the first 20 of the card's initial states, the same states for every point.
entry: stack_d1/full
curve_episodes: 20
settings:
  # batch size at equal samples (8,000 x 32 = 256,000 windows): the cosine over the shorter run,
  # a kept checkpoint every 64,000 windows as in the reference
  batch64: [--data.batch_size=64, --trainer.max_steps=4000, --trainer.val_check_interval=1000]
  batch128: [--data.batch_size=128, --trainer.max_steps=2000, --trainer.val_check_interval=500]
  # warm-up
  warmup0: [--model.warmup_steps=0]
  warmup1000: [--model.warmup_steps=1000]
  # demonstrations: the first 100 of the store, and a 400-episode store (simulated on the first run,
  # ~35 minutes with 2 workers; its first 200 episodes are the 200-episode store's)
  demos100: [--data.n_demo=100]
  demos400: [--data.path=data/stack_d1_400.zarr, --data.n_demo=400, --data.recipe.init_args.episodes=400]
  # the 400-episode store for about the recipe's 12 epochs (~14): its 8,000-step curve was still rising
  # on 50 states (docs/recipe.md, "More demonstrations"); the cosine over the 16,000 steps
  demos400-16k: [--data.path=data/stack_d1_400.zarr, --data.n_demo=400, --data.recipe.init_args.episodes=400,
                 --trainer.max_steps=16000]
