# The encoder the paper describes ("follows Canonical Policy"), layer by layer as the authors'
# released code has it: VN network with normalized graph features (k = 10, 48 channels, 4 blocks of two VN
# layers; 57,744 parameters), VN frame regressor 48 -> 480 -> 240 -> 2 (426,720), PointMLP-style
# aggregation encoder on all points of both observation steps (D = 64, k = 10; 645,824), state MLP
# -> 64 -> 64. Exactly SE(3)-equivariant (frame in metric coordinates). SO2 keeps only the yaw.
model:
  encoder:
    class_path: equiform.stages.PaperVNCanonicalEncoder
