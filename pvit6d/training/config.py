"""Training configuration: a dataclass read from a JSON or TOML file plus `--key=value` overrides.

Unknown keys (in the file or the overrides) are errors. Nested sections use dotted keys on the
command line (`--augment.box_shift=0.2`). The resolved configuration is written next to the run's
checkpoints (`OUT_DIR/config.json`).
"""

from __future__ import annotations

import dataclasses
import json
import types
import typing
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import tomllib

from pvit6d.data.augment import AugmentConfig
from pvit6d.training.losses import LossConfig


class ConfigError(ValueError):
    """A training configuration key or value that is not accepted."""


@dataclass(frozen=True)
class TrainConfig:
    # data
    train_dirs: tuple[str, ...] = ()  # BOP split folders with training scenes (e.g. DATA/train)
    models_dirs: tuple[str, ...] = ()  # BOP models/ folders; their objects are the model's classes
    val_dirs: tuple[str, ...] = ()  # held-out split folders; empty: `val_fraction` of the images
    val_fraction: float = 0.02
    out_dir: str = "runs/pvit6d"
    name: str = "pvit6d"
    # model
    variant: str = "s"
    scca: str = "attn-q"
    z_mode: str = "sizp"
    allocentric: bool = True
    input_size: int = 0  # 0: the variant's image size
    head_hidden: int = 256
    drop_path_rate: float = 0.1
    abs_pos: bool = False  # learned absolute position embedding of the patch tokens (from scratch)
    amodal_head: bool = False  # a head that predicts the whole box from the visible one (for the box fit)
    amodal_lr_scale: float = 1.0  # that head's lr is lr * amodal_lr_scale
    amodal_head_only: bool = False  # train that head alone: every other weight stays the init_checkpoint's
    init_weights: str = ""  # optional local MViTv2 ImageNet checkpoint (timm or facebookresearch layout)
    init_checkpoint: str = ""  # optional PViT-6D checkpoint folder to fine-tune from (same network, same objects)
    # Hybrid variants (a pretrained CNN stem, e.g. "lite0"): a new run starts the stem from the ImageNet weights
    # of its package (the train extra); its lr is lr * stem_lr_scale, and 0 freezes it (no gradients at all).
    # With stem_lr_scale > 0, the stem convolution and the first stem_frozen_stages block stages stay frozen
    # all the same (0: the whole stem trains).
    pretrained_stem: bool = True
    stem_lr_scale: float = 0.0
    stem_frozen_stages: int = 0
    # optimisation (the paper's recipe)
    epochs: int = 150
    epoch_size: int = 0  # samples per epoch (0: every instance once)
    # Added to the epoch number that seeds each epoch's sample order and augmentations: a run continued
    # from init_checkpoint sets it to the first run's epoch count, so it draws new samples, not the same ones.
    data_epoch_offset: int = 0
    batch_size: int = 192  # global, split across ranks
    lr: float = 1.2e-4
    weight_decay: float = 1e-4
    warmup_epochs: float = 2.0
    grad_clip: float = 0.1
    patience: int = 15  # early stopping on the validation ADD(-S) recall
    precision: str = "auto"  # bf16 autocast where supported
    max_steps: int = 0  # stop after this many optimiser steps in total (0: no limit; for tests)
    # Stop once this many minutes of training (this process, since its start or resume) have passed: the epoch
    # in progress ends there, is validated and saved like a whole one (0: no limit). For same-budget comparisons.
    max_minutes: float = 0.0
    # samples
    min_visib_fract: float = 0.1
    fp_wrong_class: float = 0.1
    fp_background: float = 0.05
    augment: AugmentConfig = field(default_factory=AugmentConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    # running
    workers: int = 2
    seed: int = 0
    log_every: int = 20
    keep_checkpoints: int = 2
    progress: bool = True


def _coerce(value: Any, annotation: Any, key: str) -> Any:
    """Check/convert one value to the field's type."""
    origin = typing.get_origin(annotation)
    if annotation is bool:
        if isinstance(value, bool):
            return value
        if isinstance(value, str) and value.lower() in ("true", "false", "1", "0"):
            return value.lower() in ("true", "1")
    elif annotation is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
    elif annotation is float:
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return float(value)
    elif annotation is str:
        if isinstance(value, str):
            return value
    elif origin is tuple:
        if isinstance(value, str):
            value = [v for v in value.split(",") if v]
        if isinstance(value, (list, tuple)) and all(isinstance(v, str) for v in value):
            return tuple(value)
    elif origin in (typing.Union, types.UnionType):
        return value
    raise ConfigError(f"config key {key!r}: expected {getattr(annotation, '__name__', annotation)}, got {value!r}")


def _build(cls: type, values: dict[str, Any], prefix: str = "") -> Any:
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(values) - names)
    if unknown:
        raise ConfigError(f"unknown config keys {[prefix + k for k in unknown]}; known: {sorted(names)}")
    kwargs = {}
    for name, value in values.items():
        hint = hints[name]
        if dataclasses.is_dataclass(hint):
            if not isinstance(value, dict):
                raise ConfigError(f"config key {prefix + name!r} must be a table/object of {hint.__name__} fields")
            kwargs[name] = _build(hint, value, f"{prefix}{name}.")
        else:
            kwargs[name] = _coerce(value, hint, prefix + name)
    return cls(**kwargs)


def _parse_override(text: str) -> tuple[list[str], Any]:
    if not text.startswith("--") or "=" not in text:
        raise ConfigError(f"override {text!r} must look like --key=value")
    key, raw = text[2:].split("=", 1)
    try:
        value = json.loads(raw)
    except json.JSONDecodeError:
        value = raw
    return key.split("."), value


def load_config(path: str | Path | None, overrides: Sequence[str] = ()) -> TrainConfig:
    """Read a JSON/TOML config (or defaults when path is None) and apply --key=value overrides."""
    values: dict[str, Any] = {}
    if path is not None:
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"training config not found: {path}")
        text = path.read_text()
        try:
            values = tomllib.loads(text) if path.suffix == ".toml" else json.loads(text)
        except (tomllib.TOMLDecodeError, json.JSONDecodeError) as exc:
            raise ConfigError(f"cannot parse training config {path}: {exc}") from exc
    for text in overrides:
        keys, value = _parse_override(text)
        node = values
        for k in keys[:-1]:
            node = node.setdefault(k, {})
            if not isinstance(node, dict):
                raise ConfigError(f"override {text!r}: {k!r} is not a section")
        node[keys[-1]] = value
    return _build(TrainConfig, values)


def config_to_dict(cfg: TrainConfig) -> dict[str, Any]:
    return dataclasses.asdict(cfg)
