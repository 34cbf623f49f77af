# Keep the EMA weights of the last 10 epochs as safetensors (inference weights + normalizer only)
# in <default_root_dir>/snapshots: the paper's protocol evaluates their mean success,
#   equiform eval --checkpoint <default_root_dir> --task TASK --episodes 50
trainer:
  callbacks:
    - class_path: equiform.training.snapshots.EMASnapshots
      init_args:
        keep_last: 10
