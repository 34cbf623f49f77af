"""Rolling a policy out in simulation: `equiform eval` (clean, noisy, moved and partial
observations) and the rollout callback of training."""
