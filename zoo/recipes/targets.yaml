# The zoo's acceptance targets: every card checks its entry against them (equiform/zoo/targets.py)
# and says "met" or "missed" with the numbers; a miss is reported, never tuned away.
clean_success:  # minimum clean success rate over the card's 50 episodes
  lift/full: 0.9
  lift/dp3: 0.9
  stack_d1/full: 0.6
# equivariant entries keep their clean success (within its 95 % interval) under this condition;
# a world-frame (DP3) entry drops below it
keeps_clean_under: obs_rotate_deg_180
# entries with the geometric denoiser and a VN encoder beat the task's baseline entry under this condition
beats_baseline_under: {baseline: dp3, condition: noise_std_0.01}
