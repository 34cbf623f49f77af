# Training-time corruption of the raw clouds before the denoiser (equiform/stages/augmentation.py):
# what a depth camera and `equiform eval --partial P` give the policy. Every cloud draws a strength
# s ~ U(0, 1) that scales the fractions below, so training sees clean and corrupted clouds alike;
# the largest amounts (10 % cropped as one region, 10 % dropped, 10 % outliers) exceed what
# --partial 0.2 corrupts (6.7 % each). With the denoiser cache (data.denoise_cache: auto) every
# stored frame gets cache_variants augmented-then-denoised variants, computed once.
#   equiform fit --config zoo/stack_d1.yaml --config configs/augmentation/camera.yaml
model:
  augmentation:
    class_path: equiform.stages.CloudAugmentation
    init_args:
      crop: 0.1
      dropout: 0.1
      outliers: 0.1
      insert: 0.0
      jitter_std: 0.003
      random_strength: true
      per_history: false
      cache_variants: 4
      seed: 0
