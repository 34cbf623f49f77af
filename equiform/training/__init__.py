"""Training: the LightningCLI wiring of `equiform fit`, atomic checkpoints and resumption, EMA
snapshots, validation pictures, the training time read back from a run's logs."""
