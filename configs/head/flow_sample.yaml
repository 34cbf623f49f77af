# Flow-matching head with the DDIM head's parametrization: the network predicts the data end
# x̂_1 (L1 loss, as the DDIM head), and the sampler's 10 Euler steps follow the straight path
# through x_t and x̂_1 with x̂_1 clamped to [-1, 1] at every step (equiform/stages/heads/flow_matching.py).
#   equiform fit --config zoo/stack_d1.yaml --config configs/head/flow_sample.yaml
# Every init arg is restated (see configs/head/flow.yaml).
model:
  head:
    class_path: equiform.stages.FlowMatchingHead
    init_args:
      num_inference_steps: 10
      integrator: euler
      time_scale: 100.0
      clip_sample: true
      loss_type: l1
      prediction_type: sample
