"""Loss curves of a training run as a PNG (matplotlib, no display needed)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any


def plot_curves(history: Sequence[dict[str, Any]], path: Path) -> Path:
    """Per-epoch training losses, validation loss, validation ADD(-S) recall and IoU."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    epochs = [h["epoch"] for h in history]
    fig, axes = plt.subplots(1, 3, figsize=(15, 4))
    for key in ("train_loss", "train_rot", "train_centroid", "train_z", "train_conf", "val_loss"):
        if all(key in h for h in history):
            axes[0].plot(epochs, [h[key] for h in history], label=key, marker="." if len(epochs) < 30 else None)
    axes[0].set_yscale("log")
    axes[0].set_title("losses")
    axes[0].legend(fontsize=8)
    axes[1].plot(epochs, [h.get("val_add_s_recall", float("nan")) for h in history], color="tab:green")
    axes[1].set_title("validation ADD(-S) recall @ 0.1 d (%)")
    axes[2].plot(epochs, [h.get("val_iou", float("nan")) for h in history], color="tab:purple")
    axes[2].set_title("validation mean 3D IoU")
    for ax in axes:
        ax.set_xlabel("epoch")
        ax.grid(alpha=0.3)
    fig.tight_layout()
    tmp = path.with_name(f".{path.name}.tmp.png")
    fig.savefig(tmp, dpi=90)
    plt.close(fig)
    tmp.replace(path)
    return path
