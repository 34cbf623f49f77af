# DDPM head: same training as the DDIM head, ancestral sampling over all 100 steps (100 network
# calls per chunk). Overlay on a task config to swap the head and keep its noise network:
#   equiform fit --config zoo/stack_d1.yaml --config configs/head/ddpm.yaml
# (jsonargparse carries init_args the new class accepts, here noise_net, across a class_path
# change and drops the rest, so DDIM-only keys such as num_inference_steps do not reach DDPMHead.)
model:
  head:
    class_path: equiform.stages.DDPMHead
    init_args:
      num_train_timesteps: 100
      beta_schedule: squaredcos_cap_v2
      prediction_type: sample
      clip_sample: true
      loss_type: l1
