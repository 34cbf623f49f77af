# The flow-matching head against DDIM on stack_d1/full's recipe (8,000 steps, the zoo's budget;
# `equiform experiment recipe --study zoo/recipes/study_heads_stack_d1.yaml`). The zoo's
# stack_d1/full (DDIM, x0 prediction, L1) and stack_d1/full-flow (velocity, MSE) entries are the
# first two rows of this comparison on their cards; this study adds the flow head with the DDIM
# head's parametrization (configs/head/flow_sample.yaml: x̂_1 prediction, L1, clamped per step).
entry: stack_d1/full
curve_episodes: 20
settings:
  flow-sample: [--config=configs/head/flow_sample.yaml, --trainer.val_check_interval=2000]
