# The zoo's acceptance targets: every card checks its entry against them (equiform/zoo/targets.py)
# and says "met" or "missed" with the numbers; a miss is reported, never tuned away. The Stack D1
# targets are zoo v2's (the paper's level: EquiForm 94 %, Canonical Policy 79 %, DP3 23 % clean).
clean_success:  # minimum clean success rate over the card's 50 episodes
  lift/full: 0.9
  lift/dp3: 0.9
  stack_d1/full: 0.85
  stack_d1/cp: 0.7
condition_success:  # minimum success rate under a named evaluation condition
  stack_d1/full: {obs_rotate_deg_180: 0.85}
clean_margin:  # clean success against another entry of the task (success-rate units)
  stack_d1/full: {above: cp, margin: 0.10}
  stack_d1/geo: {above: cp, margin: 0.10}
  stack_d1/full-flow: {within: full, margin: 0.10}
# equivariant entries keep their clean success (within its 95 % interval) under this condition;
# a world-frame (DP3) entry drops below it
keeps_clean_under: obs_rotate_deg_180
# entries with the geometric denoiser and a VN encoder beat the task's baseline entry under this condition
beats_baseline_under: {baseline: dp3, condition: noise_std_0.01}
