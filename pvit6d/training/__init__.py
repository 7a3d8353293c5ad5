"""Training: the loop (`pvit6d train`, torchrun-ready), its config, losses and loss-curve plots.

    train     the loop, its checkpoints and exact resume (`python -m pvit6d.training.train CONFIG`)
    config    the `TrainConfig` dataclass from a JSON or TOML file plus `--key=value` overrides
    losses    the pose and confidence losses
    plots     the loss curves of a run as a PNG
"""
