# DDIM head (the paper's): 100 training steps, cosine schedule, predicts x0, 10 inference steps.
model:
  head:
    class_path: equiform.stages.DDIMHead
    init_args:
      num_train_timesteps: 100
      beta_schedule: squaredcos_cap_v2
      prediction_type: sample
      num_inference_steps: 10
      clip_sample: true
      loss_type: l1
