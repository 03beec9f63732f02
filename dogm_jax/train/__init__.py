"""Training: losses, the pure data-parallel step, checkpoints and the trainer."""
