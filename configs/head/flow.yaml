# Flow-matching head: linear (rectified-flow) path, velocity prediction, 10 Euler steps.
# Few-step / one-step sampling: --model.head.init_args.num_inference_steps 4 (or 1).
# Overlay on a task config to swap the head and keep its noise network:
#   equiform fit --config zoo/stack_d1.yaml --config configs/head/flow.yaml
# Every init arg is restated because jsonargparse carries same-named args (clip_sample,
# loss_type, num_inference_steps, prediction_type) over from the previous head when class_path
# changes. configs/head/flow_sample.yaml is the same head predicting x̂_1, as the DDIM head does.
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
