# The two-arm entries' budget (two_arm_lift/full, two_arm_handover/full), merged after
# zoo/recipes/cpu.yaml: 2,500 optimizer steps at learning rate 5e-4, the CPU run of
# zoo/two_arm_lift.yaml that the README describes (20/20 clean on the evaluation seeds), with a
# kept checkpoint every 500 steps for the learning curve.
trainer:
  max_steps: 2500
  val_check_interval: 500
model:
  lr: 5.0e-4
