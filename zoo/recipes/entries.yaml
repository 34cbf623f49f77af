# The recipe of every shipped zoo entry: `equiform zoo train ENTRY` merges these configs in order
# (task config, ablation overlay, CPU recipe (+ the stack step budget), then the encoder size). All stack_d1 entries share
# one recipe: the same demonstrations, steps, seed and schedule; only the ablation overlay differs.
# The VN entries use the small VN encoder (configs/encoder/vn_small.yaml): the authors' encoder
# costs ~1.9 s per step on a 2-core CPU (benchmarks/RESULTS.md), 4x the whole small step, and does
# not fit the CPU budget of one entry (about 2 hours); it remains zoo/stack_d1.yaml's (GPU) recipe.
lift/full: [zoo/lift.yaml, configs/ablation/full.yaml, zoo/recipes/cpu.yaml, configs/encoder/vn_small.yaml]
lift/dp3: [zoo/lift.yaml, configs/ablation/dp3.yaml, zoo/recipes/cpu.yaml]
stack_d1/full: [zoo/stack_d1.yaml, configs/ablation/full.yaml, zoo/recipes/cpu.yaml, zoo/recipes/cpu_stack.yaml, configs/encoder/vn_small.yaml]
stack_d1/geo: [zoo/stack_d1.yaml, configs/ablation/geo.yaml, zoo/recipes/cpu.yaml, zoo/recipes/cpu_stack.yaml, configs/encoder/vn_small.yaml]
stack_d1/contra: [zoo/stack_d1.yaml, configs/ablation/contra.yaml, zoo/recipes/cpu.yaml, zoo/recipes/cpu_stack.yaml, configs/encoder/vn_small.yaml]
stack_d1/cp: [zoo/stack_d1.yaml, configs/ablation/cp.yaml, zoo/recipes/cpu.yaml, zoo/recipes/cpu_stack.yaml, configs/encoder/vn_small.yaml]
stack_d1/dp3: [zoo/stack_d1.yaml, configs/ablation/dp3.yaml, zoo/recipes/cpu.yaml, zoo/recipes/cpu_stack.yaml]
stack_d1/full-flow: [zoo/stack_d1.yaml, configs/ablation/full.yaml, configs/head/flow_sample.yaml, zoo/recipes/cpu.yaml, zoo/recipes/cpu_stack.yaml, configs/encoder/vn_small.yaml]
# The robust family (issue 24): the same recipe as the entry it is named after, plus the training
# augmentation of the raw clouds (configs/augmentation/camera.yaml); full-robust also gets the
# denoiser's outlier step (configs/denoiser/outlier_step.yaml); cp-robust keeps plain FPS, as the
# Canonical Policy baseline does.
stack_d1/full-robust: [zoo/stack_d1.yaml, configs/ablation/full.yaml, zoo/recipes/cpu.yaml, zoo/recipes/cpu_stack.yaml, configs/encoder/vn_small.yaml, configs/augmentation/camera.yaml, configs/denoiser/outlier_step.yaml]
stack_d1/cp-robust: [zoo/stack_d1.yaml, configs/ablation/cp.yaml, zoo/recipes/cpu.yaml, zoo/recipes/cpu_stack.yaml, configs/encoder/vn_small.yaml, configs/augmentation/camera.yaml]
# Two arms (the robotwin layout): the small VN encoder and the CPU recipe, with the two-arm budget.
two_arm_lift/full: [zoo/two_arm_lift.yaml, configs/ablation/full.yaml, zoo/recipes/cpu.yaml, zoo/recipes/cpu_two_arm.yaml, configs/encoder/vn_small.yaml]
two_arm_handover/full: [zoo/two_arm_handover.yaml, configs/ablation/full.yaml, zoo/recipes/cpu.yaml, zoo/recipes/cpu_two_arm.yaml, configs/encoder/vn_small.yaml]
