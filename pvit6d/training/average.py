"""`pvit6d average CKPT CKPT [...] --out DIR`: one checkpoint whose weights are the mean of several.

Runs trained from the same start on the same kind of data land in one basin of the loss, and the
element-wise mean of their weights usually scores at least as well as the best of them, with less of the
spread between checkpoints (stochastic weight averaging, Izmailov et al., UAI 2018; "model soups",
Wortsman et al., ICML 2022). Every floating-point tensor is averaged, batch-norm running statistics
included; integer counters (`num_batches_tracked`) are taken from the first checkpoint. The inputs must
share the network config, the preprocessing and the objects; a calibration is not carried over, since
thresholds belong to the weights they were measured on (`pvit6d calibrate --save` the result).
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from pathlib import Path

import torch

from pvit6d.models.checkpoint import Checkpoint, CheckpointError, load_checkpoint, save_checkpoint
from pvit6d.models.pvit6d import PViT6D


def _check_compatible(first: Checkpoint, other: Checkpoint) -> None:
    for what, a, b in (("network config", first.config, other.config),
                       ("preprocessing", first.preprocessing, other.preprocessing),
                       ("objects", first.objects, other.objects)):
        if a != b:
            raise CheckpointError(f"cannot average {other.path} with {first.path}: their {what} differ")


def average_state(states: Sequence[dict[str, torch.Tensor]]) -> dict[str, torch.Tensor]:
    """Element-wise mean (in float64, cast back) of floating tensors; other tensors from the first state."""
    out = {}
    for key, first in states[0].items():
        if first.is_floating_point():
            out[key] = (sum(s[key].double() for s in states) / len(states)).to(first.dtype)
        else:
            out[key] = first.clone()
    return out


def average_checkpoints(paths: Sequence[str | Path], out_dir: str | Path) -> Path:
    """Write the weight average of the checkpoints at `paths` (two or more) to `out_dir`; returns it."""
    if len(paths) < 2:
        raise ValueError(f"average needs two or more checkpoints, got {len(paths)}")
    out_dir = Path(out_dir)
    if any(out_dir.resolve() == Path(p).resolve() for p in paths):
        raise ValueError(f"the output folder {out_dir} is one of the inputs; choose another")
    ckpts = [load_checkpoint(p) for p in paths]
    for other in ckpts[1:]:
        _check_compatible(ckpts[0], other)
    model = PViT6D(ckpts[0].config)
    model.load_state_dict(average_state([c.model.state_dict() for c in ckpts]))
    sources = [{"path": str(c.path), "sha256": c.sidecar["weights"]["sha256"]} for c in ckpts]
    extra = {"name": ckpts[0].sidecar.get("name", ""), "averaged_from": sources}
    return save_checkpoint(out_dir, model, ckpts[0].objects, ckpts[0].preprocessing, extra=extra)


def add_average_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("checkpoints", nargs="+", metavar="CKPT", help="checkpoint folders to average (two or more)")
    p.add_argument("--out", required=True, help="folder for the averaged checkpoint")


def run_average(args: argparse.Namespace) -> int:
    out = average_checkpoints(args.checkpoints, args.out)
    print(f"wrote the average of {len(args.checkpoints)} checkpoints to {out}")
    return 0
