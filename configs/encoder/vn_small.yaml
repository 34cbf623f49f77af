# The small VN encoder (VNCanonicalEncoder's defaults): one VN layer per block on unnormalized graph
# features (55,584 parameters), regressor 48 -> 480 -> 240 -> 2 with input-side directions (276,960),
# and a 51,264-parameter invariant encoder over FPS stages of 64 and 16 centres. Not the authors'
# architecture (that is configs/encoder/vn_paper.yaml); its features are 25x and the whole encoder 4x cheaper
# (fwd+bwd, B = 32; benchmarks/RESULTS.md).
model:
  encoder:
    class_path: equiform.stages.VNCanonicalEncoder
