"""Checkpoints: the contract between training and serving.

A checkpoint is a folder with two files, and a third once calibrated:
  model.safetensors  the weights (safetensors: plain tensors, nothing executable)
  model.json         the sidecar: model config, preprocessing, per-object metadata (id, name,
                     diameter, extent, box, symmetries), the weights' SHA-256, optional training info,
                     and the calibration file's SHA-256 when there is one.
  calibration.json   optional: per-object confidence thresholds (pvit6d/calibration.py), written by
                     `pvit6d calibrate --save`; loading refuses it when its checksum does not match.
Loading reads JSON and safetensors only (never unpickles) and refuses weights whose checksum does not
match the sidecar. Both files are written to temporary names and renamed, so a crash never leaves a
half-written checkpoint behind under the final name.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from safetensors.torch import load_file, save_file

from pvit6d.calibration import CALIBRATION_FILE, CalibrationError, CalibrationSet
from pvit6d.models.pvit6d import PViT6D, PViT6DConfig
from pvit6d.pixel_norm import IMAGENET_MEAN, IMAGENET_STD

FORMAT = "pvit6d.checkpoint"
FORMAT_VERSION = 1
WEIGHTS_FILE = "model.safetensors"
SIDECAR_FILE = "model.json"


class CheckpointError(ValueError):
    """A checkpoint that cannot be loaded: missing file, wrong format, bad checksum, bad weights."""


@dataclass(frozen=True)
class Preprocessing:
    """How a RoI becomes the network input (stored with the weights)."""

    input_size: int = 224
    roi_scale: float = 1.2
    mean: tuple[float, float, float] = IMAGENET_MEAN  # RGB, on [0, 1] pixel values
    std: tuple[float, float, float] = IMAGENET_STD

    @classmethod
    def for_model(cls, config: PViT6DConfig) -> Preprocessing:
        """The preprocessing a network expects: its input size, and its pretrained stem's normalisation if any."""
        from pvit6d.models.cnn_stem import get_stem_spec
        from pvit6d.models.mvitv2 import VARIANTS

        stem = VARIANTS[config.variant].stem
        if stem == "conv":
            return cls(input_size=config.input_size)
        spec = get_stem_spec(stem)
        return cls(input_size=config.input_size, mean=spec.mean, std=spec.std)

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> Preprocessing:
        known = {f.name for f in dataclasses.fields(cls)}
        if set(values) - known:
            raise CheckpointError(f"unknown preprocessing keys {sorted(set(values) - known)}")
        v = dict(values)
        for key in ("mean", "std"):
            if key in v:
                v[key] = tuple(float(x) for x in v[key])
        return cls(**v)


@dataclass
class Checkpoint:
    """A loaded checkpoint: the model (eval mode, on CPU) and its sidecar."""

    model: PViT6D
    preprocessing: Preprocessing
    objects: list[dict[str, Any]]  # per class index: {"id", "name", "diameter", "extent", "box_min", ...}
    sidecar: dict[str, Any]
    path: Path
    calibration: CalibrationSet | None = None

    @property
    def config(self) -> PViT6DConfig:
        return self.model.config


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _atomic_write_text(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    tmp.write_text(text)
    os.replace(tmp, path)


def save_checkpoint(
    directory: str | Path,
    model: PViT6D,
    objects: list[dict[str, Any]],
    preprocessing: Preprocessing | None = None,
    extra: dict[str, Any] | None = None,
) -> Path:
    """Write model.safetensors + model.json into `directory` (created); returns the directory.

    `objects` is the per-class metadata in class-index order (ObjectRegistry.to_metadata()).
    """
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    cfg = model.config
    if len(objects) != cfg.num_objects:
        raise CheckpointError(f"{len(objects)} objects given for a model of {cfg.num_objects} classes")
    pre = preprocessing or Preprocessing.for_model(cfg)
    if pre.input_size != cfg.input_size:
        raise CheckpointError(f"preprocessing input_size {pre.input_size} != model input_size {cfg.input_size}")
    state = {k: v.detach().to("cpu").contiguous() for k, v in model.state_dict().items()}
    weights = directory / WEIGHTS_FILE
    tmp = weights.with_name(f".{weights.name}.tmp{os.getpid()}")
    save_file(state, str(tmp), metadata={"format": FORMAT})
    digest = sha256_file(tmp)
    os.replace(tmp, weights)
    sidecar = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "model": dataclasses.asdict(cfg),
        "preprocessing": dataclasses.asdict(pre),
        "objects": objects,
        "weights": {"file": WEIGHTS_FILE, "sha256": digest, "bytes": weights.stat().st_size},
        **(extra or {}),
    }
    _atomic_write_text(directory / SIDECAR_FILE, json.dumps(sidecar, indent=2) + "\n")
    return directory


def read_sidecar(path: str | Path) -> tuple[Path, dict[str, Any]]:
    """Locate and parse a checkpoint's sidecar; `path` is the folder or its model.json."""
    path = Path(path)
    sidecar_path = path / SIDECAR_FILE if path.is_dir() else path
    if not sidecar_path.is_file():
        raise CheckpointError(f"checkpoint sidecar not found: {sidecar_path} (expected a folder with {SIDECAR_FILE})")
    try:
        sidecar = json.loads(sidecar_path.read_text())
    except json.JSONDecodeError as exc:
        raise CheckpointError(f"checkpoint sidecar {sidecar_path} is not valid JSON: {exc}") from exc
    if not isinstance(sidecar, dict) or sidecar.get("format") != FORMAT:
        raise CheckpointError(f"{sidecar_path} is not a {FORMAT} sidecar (format={sidecar.get('format')!r})")
    if sidecar.get("format_version") != FORMAT_VERSION:
        raise CheckpointError(f"{sidecar_path}: unsupported format_version {sidecar.get('format_version')!r}")
    return sidecar_path.parent, sidecar


def load_checkpoint(path: str | Path) -> Checkpoint:
    """Load a checkpoint folder (or its model.json): verify the checksum, build the model, load strictly."""
    directory, sidecar = read_sidecar(path)
    try:
        weights_info = sidecar["weights"]
        weights = directory / weights_info["file"]
        config = PViT6DConfig.from_dict(sidecar["model"])
        preprocessing = Preprocessing.from_dict(sidecar["preprocessing"])
        objects = list(sidecar["objects"])
    except (KeyError, TypeError, ValueError) as exc:
        raise CheckpointError(f"checkpoint sidecar in {directory} is malformed: {exc}") from exc
    if not weights.is_file():
        raise CheckpointError(f"checkpoint weights not found: {weights}")
    digest = sha256_file(weights)
    if digest != weights_info.get("sha256"):
        raise CheckpointError(
            f"checksum mismatch for {weights}: file has sha256 {digest}, sidecar says {weights_info.get('sha256')}"
        )
    if len(objects) != config.num_objects:
        raise CheckpointError(f"sidecar lists {len(objects)} objects for a model of {config.num_objects} classes")
    try:
        state = load_file(str(weights), device="cpu")
    except Exception as exc:  # safetensors raises its own error types for corrupt files
        raise CheckpointError(f"cannot read weights {weights}: {exc}") from exc
    model = PViT6D(config)
    missing, unexpected = model.load_state_dict(state, strict=False)
    if missing or unexpected:
        raise CheckpointError(
            f"weights in {weights} do not fit the model: missing {missing[:5]}, unexpected {unexpected[:5]}"
        )
    model.eval()
    return Checkpoint(model=model, preprocessing=preprocessing, objects=objects, sidecar=sidecar, path=directory,
                      calibration=read_calibration(directory, sidecar))


def read_calibration(directory: Path, sidecar: dict[str, Any]) -> CalibrationSet | None:
    """The checkpoint's calibration (None if it has none); CheckpointError if its file or checksum is off."""
    entry = sidecar.get("calibration")
    if entry is None:
        return None
    if not isinstance(entry, dict) or not isinstance(entry.get("file"), str) or "sha256" not in entry:
        raise CheckpointError(f"checkpoint sidecar in {directory}: malformed calibration entry {entry!r}")
    path = directory / entry["file"]
    if not path.is_file():
        raise CheckpointError(f"checkpoint calibration not found: {path} (named in {directory / SIDECAR_FILE})")
    digest = sha256_file(path)
    if digest != entry["sha256"]:
        raise CheckpointError(
            f"checksum mismatch for {path}: file has sha256 {digest}, sidecar says {entry['sha256']}"
        )
    try:
        return CalibrationSet.from_json(json.loads(path.read_text()))
    except (json.JSONDecodeError, CalibrationError) as exc:
        raise CheckpointError(f"checkpoint calibration {path} is malformed: {exc}") from exc


def save_calibration(directory: str | Path, calibration: CalibrationSet) -> Path:
    """Write calibration.json into a checkpoint folder and record its SHA-256 in model.json (both atomically)."""
    directory, sidecar = read_sidecar(directory)
    path = directory / CALIBRATION_FILE
    _atomic_write_text(path, json.dumps(calibration.to_json(), indent=1) + "\n")
    sidecar["calibration"] = {"file": CALIBRATION_FILE, "sha256": sha256_file(path)}
    _atomic_write_text(directory / SIDECAR_FILE, json.dumps(sidecar, indent=2) + "\n")
    return path

