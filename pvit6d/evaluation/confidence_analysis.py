"""How well the predicted confidence tracks pose quality (the paper's confidence analysis).

- Spearman's rho between predicted confidence and the GT 3D IoU of the pose (all estimates, and
  those with confidence > 0.5 as in the paper).
- ADD(-S) recall as a function of the confidence threshold, per object: at threshold c, a target
  counts as recalled if its estimate is correct AND has confidence >= c (rejected poses are misses).
- Plots of both (PNG).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.stats import spearmanr

THRESHOLDS = np.round(np.arange(0.0, 1.0001, 0.01), 2)


@dataclass(frozen=True)
class ConfidencePoint:
    """One target's estimate: its object, confidence, GT 3D IoU and ADD(-S) success."""

    obj_id: int
    confidence: float
    iou: float
    success: bool


def spearman(points: Sequence[ConfidencePoint], min_confidence: float | None = None) -> float | None:
    """Spearman's rho of confidence vs IoU (None with fewer than 3 points or no variation)."""
    sel = [p for p in points if min_confidence is None or p.confidence > min_confidence]
    if len(sel) < 3:
        return None
    conf = np.array([p.confidence for p in sel])
    iou = np.array([p.iou for p in sel])
    if np.ptp(conf) == 0 or np.ptp(iou) == 0:
        return None
    return float(spearmanr(conf, iou).statistic)


def recall_vs_threshold(points: Sequence[ConfidencePoint], n_targets: dict[int, int]) -> dict[int, np.ndarray]:
    """Per object: recall (%) at each of THRESHOLDS; targets without an estimate count as misses."""
    curves = {}
    for obj_id, n in n_targets.items():
        conf = np.array([p.confidence for p in points if p.obj_id == obj_id and p.success])
        curves[obj_id] = np.array([100.0 * np.sum(conf >= c) / max(n, 1) for c in THRESHOLDS])
    return curves


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_recall_vs_threshold(curves: dict[int, np.ndarray], path: Path) -> Path:
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(7, 4.5))
    for obj_id, curve in curves.items():
        ax.plot(THRESHOLDS, curve, label=f"obj {obj_id}")
    ax.set_xlabel("confidence threshold")
    ax.set_ylabel("ADD(-S) recall @ 0.1 d (%)")
    ax.set_title("Recall of poses kept at each confidence threshold")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, ncol=2)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def plot_confidence_vs_iou(points: Sequence[ConfidencePoint], path: Path, rho: float | None) -> Path:
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(5.5, 5))
    ok = [p for p in points if p.success]
    bad = [p for p in points if not p.success]
    ax.scatter([p.iou for p in ok], [p.confidence for p in ok], s=10, c="tab:green", label="ADD(-S) correct")
    ax.scatter([p.iou for p in bad], [p.confidence for p in bad], s=10, c="tab:red", label="ADD(-S) wrong")
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1)
    ax.set_xlabel("3D IoU of the pose with the ground truth")
    ax.set_ylabel("predicted confidence")
    ax.set_title("Confidence vs 3D IoU" + (f" (Spearman rho {rho:.2f})" if rho is not None else ""))
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path
