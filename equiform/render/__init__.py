"""Pictures without a GUI toolkit: PNG and GIF/MP4 encoding, point-cloud rasters, TensorBoard image summaries."""
