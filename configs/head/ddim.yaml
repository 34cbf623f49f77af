# DDIM head (the paper's): 100 training steps, cosine schedule, predicts x0, 10 deterministic
# inference steps (eta = 0; eta = 1 with num_inference_steps = 100 is DDPM's sampler).
# Overlay on a task config to swap the head and keep its noise network:
#   equiform fit --config zoo/stack_d1.yaml --config configs/head/ddim.yaml
model:
  head:
    class_path: equiform.stages.DDIMHead
    init_args:
      num_train_timesteps: 100
      beta_schedule: squaredcos_cap_v2
      prediction_type: sample
      num_inference_steps: 10
      eta: 0.0
      clip_sample: true
      set_alpha_to_one: true
      loss_type: l1
