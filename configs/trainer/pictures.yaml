# Pictures of one fixed validation window in TensorBoard after every validation (Images dashboard,
# pictures/*): the raw, denoised and canonical point clouds and the predicted vs demonstrated
# end-effector positions of the action chunk (equiform/training/validation_pictures.py). Also on the command
# line: --trainer.callbacks+=equiform.training.validation_pictures.ValidationPictures
trainer:
  callbacks+:  # "+" appends to the callbacks of the configs before it (jsonargparse)
    - class_path: equiform.training.validation_pictures.ValidationPictures
      init_args:
        sample_index: 0
