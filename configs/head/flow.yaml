# Flow-matching head: linear (rectified-flow) path, velocity prediction, 10 Euler steps.
# Few-step / one-step sampling: --model.head.init_args.num_inference_steps 4 (or 1).
# Overlay on a task config to swap the head and keep its noise network:
#   equiform fit --config zoo/stack_d1.yaml --config configs/head/flow.yaml
# Every init arg is restated because jsonargparse carries same-named args (clip_sample,
# loss_type, num_inference_steps, prediction_type) over from the previous head when class_path
# changes. configs/head/flow_sample.yaml is the same head predicting x̂_1, as the DDIM head does;
# zoo v2's stack_d1/full-flow uses that one: at 2,000 steps of its recipe this velocity head solved
# 2/20 Stack D1 states and the x̂_1 head 10/20, as DDIM (docs/recipe.md).
model:
  head:
    class_path: equiform.stages.FlowMatchingHead
    init_args:
      num_inference_steps: 10
      integrator: euler
      time_scale: 100.0
      clip_sample: true
      loss_type: mse
      prediction_type: velocity
