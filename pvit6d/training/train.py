"""Training loop for PViT-6D: `pvit6d train CONFIG [--key=value ...]`.

Reads the training config (pvit6d/training/config.py), builds the object registry from the models
folders, the RoI datasets from the BOP split folders, and trains with the paper's recipe: AdamW,
linear warm-up then linear decay, gradient-norm clipping, early stopping on the validation ADD(-S)
recall. bf16 autocast where the device supports it. A run starts from scratch, from MViTv2 ImageNet
weights (`init_weights`) or from a PViT-6D checkpoint of the same network and objects (`init_checkpoint`:
fine-tuning, or training on past a finished run with a new schedule). Several processes via `torchrun`
(DistributedDataParallel; gloo on CPU, NCCL on GPU): the global batch is split across ranks.

Run folder (OUT_DIR):
  config.json          the resolved config
  log.jsonl            one JSON object per logged step and per epoch
  loss_curves.png      training / validation curves
  epoch-NNNN/          checkpoint of an epoch: model.safetensors + model.json (a serving checkpoint)
                       + optimizer.safetensors + train_state.json (to resume)
  latest.json, best.json   pointers to epoch folders, replaced atomically after the folder is
                       complete: nothing half-written is ever "latest".
Resume is automatic when OUT_DIR/latest.json exists, and continues exactly where it stopped
(epoch boundaries; data order and augmentation are seeded per epoch and sample).
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import math
import os
import shutil
import sys
import time
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
from safetensors.torch import load_file, save_file
from torch.nn.parallel import DistributedDataParallel
from torch.utils.data import DataLoader, Subset

from pvit6d.data.dataset import RoiDataset, SampleConfig
from pvit6d.device import resolve_dtype
from pvit6d.metrics import RECALL_DIAMETER_FRACTION, add_or_adds_error
from pvit6d.models.checkpoint import Preprocessing, read_sidecar, save_checkpoint
from pvit6d.models.decode import CropGeometry, decode_poses
from pvit6d.models.pvit6d import PViT6D, PViT6DConfig
from pvit6d.objects import ObjectRegistry
from pvit6d.training.config import TrainConfig, config_to_dict, load_config
from pvit6d.training.losses import PoseLoss
from pvit6d.training.plots import plot_curves

LATEST, BEST = "latest.json", "best.json"


# -- set-up ----------------------------------------------------------------------------------
def setup_distributed() -> tuple[int, int, torch.device]:
    """(rank, world_size, device) from torchrun's environment; a single process otherwise."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    if torch.cuda.is_available():
        local = int(os.environ.get("LOCAL_RANK", "0"))
        torch.cuda.set_device(local)
        device = torch.device("cuda", local)
    else:
        device = torch.device("cpu")
    if world > 1 and not dist.is_initialized():
        dist.init_process_group(backend="nccl" if device.type == "cuda" else "gloo")
    return rank, world, device


def build_registry(cfg: TrainConfig) -> ObjectRegistry:
    if not cfg.models_dirs:
        raise ValueError("training config needs models_dirs (BOP models/ folders)")
    return ObjectRegistry.merge(*(ObjectRegistry.from_models_dir(d, n_points=max(cfg.loss.n_points, 1000))
                                  for d in cfg.models_dirs))


def model_config(cfg: TrainConfig, num_objects: int) -> PViT6DConfig:
    from pvit6d.models.mvitv2 import VARIANTS

    return PViT6DConfig(
        variant=cfg.variant, num_objects=num_objects, scca=cfg.scca, z_mode=cfg.z_mode,
        allocentric=cfg.allocentric, input_size=cfg.input_size or VARIANTS[cfg.variant].img_size,
        head_hidden=cfg.head_hidden, drop_path_rate=cfg.drop_path_rate, abs_pos=cfg.abs_pos,
        amodal_head=cfg.amodal_head,
    )


def _is_val_image(split: int, scene: int, im: int, fraction: float, seed: int) -> bool:
    return np.random.default_rng([seed, 7919, split, scene, im]).random() < fraction


def build_datasets(cfg: TrainConfig, registry: ObjectRegistry, pre: Preprocessing) -> tuple[RoiDataset, RoiDataset]:
    sample = SampleConfig(
        input_size=pre.input_size, z_mode=cfg.z_mode, allocentric=cfg.allocentric, min_visib_fract=cfg.min_visib_fract,
        fp_wrong_class=cfg.fp_wrong_class, fp_background=cfg.fp_background, aug=cfg.augment, mean=pre.mean,
        std=pre.std,
    )
    if not cfg.train_dirs:
        raise ValueError("training config needs train_dirs (BOP split folders)")
    if cfg.val_dirs:
        train = RoiDataset(cfg.train_dirs, registry, sample, seed=cfg.seed)
        val_dirs = cfg.val_dirs
        val_filter = None
    else:
        def train_filter(k: int, s: int, i: int) -> bool:
            return not _is_val_image(k, s, i, cfg.val_fraction, cfg.seed)

        def val_filter(k: int, s: int, i: int) -> bool:
            return _is_val_image(k, s, i, cfg.val_fraction, cfg.seed)

        train = RoiDataset(cfg.train_dirs, registry, sample, seed=cfg.seed, image_filter=train_filter)
        val_dirs = cfg.train_dirs
    val = RoiDataset(val_dirs, registry, dataclasses.replace(sample, augment=False), seed=cfg.seed,
                     image_filter=val_filter)
    return train, val


STEM_PREFIX = "backbone.patch_embed.cnn."  # a hybrid variant's pretrained CNN stem


def param_groups(model: torch.nn.Module, weight_decay: float, lr: float, stem_lr_scale: float = 1.0,
                 amodal_lr_scale: float = 1.0) -> list[dict[str, Any]]:
    """No weight decay on biases, norms, embeddings, tokens and relative positions; a pretrained CNN stem's
    parameters at lr * stem_lr_scale (frozen ones, without requires_grad, are left out), the amodal head's at
    lr * amodal_lr_scale (in groups of its own only where that is not 1)."""
    groups: dict[tuple[str, bool], list[torch.nn.Parameter]] = {}
    scales = {"amodal": amodal_lr_scale, "rest": 1.0, "stem": stem_lr_scale}
    for name, p in model.named_parameters():
        if not p.requires_grad:
            continue
        skip = (p.ndim <= 1 or name.startswith(("rot_embed.", "trans_embed.")) or name == "scit"
                or name.endswith(("rel_pos_h", "rel_pos_w")))
        part = ("stem" if name.startswith(STEM_PREFIX) else
                "amodal" if name.startswith("amodal_head.") and amodal_lr_scale != 1.0 else "rest")
        groups.setdefault((part, skip), []).append(p)
    order = {"rest": 0, "stem": 1, "amodal": 2}  # the groups of older checkpoints (rest, stem) keep their places
    return [{"params": params, "weight_decay": 0.0 if skip else weight_decay, "lr": lr * scales[part]}
            for (part, skip), params in sorted(groups.items(), key=lambda kv: (order[kv[0][0]], kv[0][1]))]


def prepare_stem(model: PViT6D, cfg: TrainConfig, new_run: bool) -> None:
    """A hybrid variant's CNN stem: ImageNet weights for a new run (all or nothing), frozen at stem_lr_scale 0
    (or where only the amodal head trains), else frozen up to its stem_frozen_stages-th block stage."""
    from pvit6d.models.cnn_stem import CnnPatchEmbed, load_pretrained_stem

    embed = model.backbone.patch_embed
    if not isinstance(embed, CnnPatchEmbed):
        return
    if cfg.stem_lr_scale < 0:
        raise ValueError(f"stem_lr_scale must be >= 0, got {cfg.stem_lr_scale}")
    n = len(embed.cnn.blocks)
    if cfg.stem_lr_scale > 0 and not 0 <= cfg.stem_frozen_stages < n:
        raise ValueError(f"stem_frozen_stages must be in [0, {n - 1}] for a stem that trains "
                         f"(stem_lr_scale > 0; {n} freezes all of it, as stem_lr_scale = 0 does), "
                         f"got {cfg.stem_frozen_stages}")
    if new_run and cfg.pretrained_stem and not cfg.init_checkpoint:
        load_pretrained_stem(embed.cnn)
    embed.freeze_stages(n if cfg.stem_lr_scale == 0 or cfg.amodal_head_only else cfg.stem_frozen_stages)


def lr_factor(step: int, warmup_steps: int, total_steps: int) -> float:
    """Linear warm-up from ~0 to 1, then linear decay to 0 at total_steps."""
    if step < warmup_steps:
        return (step + 1) / warmup_steps
    return max(0.0, (total_steps - step) / max(1, total_steps - warmup_steps))


# -- checkpoints -----------------------------------------------------------------------------
def _write_pointer(out_dir: Path, name: str, folder: str) -> None:
    tmp = out_dir / f".{name}.tmp"
    tmp.write_text(json.dumps({"folder": folder}) + "\n")
    os.replace(tmp, out_dir / name)


def read_pointer(out_dir: Path, name: str = LATEST) -> Path | None:
    """The epoch folder a pointer file names, or None if there is no pointer."""
    p = Path(out_dir) / name
    if not p.is_file():
        return None
    folder = Path(out_dir) / json.loads(p.read_text())["folder"]
    if not folder.is_dir():
        raise FileNotFoundError(f"{p} points to a missing checkpoint folder {folder}")
    return folder


def save_training_state(folder: Path, optimizer: torch.optim.Optimizer, state: dict[str, Any]) -> None:
    """Optimizer tensors to safetensors, the rest (scalars, param groups, RNG) to JSON."""
    opt = optimizer.state_dict()
    tensors = {f"state.{i}.{k}": v.detach().cpu().contiguous()
               for i, s in opt["state"].items() for k, v in s.items() if torch.is_tensor(v)}
    tensors["rng.torch"] = torch.get_rng_state()
    save_file(tensors, str(folder / "optimizer.safetensors"))
    groups = [{k: v for k, v in g.items()} for g in opt["param_groups"]]
    (folder / "train_state.json").write_text(json.dumps({**state, "param_groups": groups}, indent=1) + "\n")


def load_training_state(folder: Path, optimizer: torch.optim.Optimizer) -> dict[str, Any]:
    state = json.loads((folder / "train_state.json").read_text())
    tensors = load_file(str(folder / "optimizer.safetensors"))
    opt_state: dict[int, dict[str, torch.Tensor]] = {}
    for key, value in tensors.items():
        if key.startswith("state."):
            _, idx, name = key.split(".", 2)
            opt_state.setdefault(int(idx), {})[name] = value
    optimizer.load_state_dict({"state": opt_state, "param_groups": state.pop("param_groups")})
    torch.set_rng_state(tensors["rng.torch"])
    return state


def _load_model_weights(model: PViT6D, folder: Path) -> None:
    directory, sidecar = read_sidecar(folder)
    state = load_file(str(directory / sidecar["weights"]["file"]))
    model.load_state_dict(state, strict=True)


def load_init_checkpoint(model: PViT6D, path: str, objects: list[dict[str, Any]]) -> None:
    """Start every weight from a PViT-6D checkpoint folder (fine-tuning, or training on past a finished run).

    The checkpoint must describe the same network (PViT6DConfig, drop_path_rate aside: it is a training
    choice) and the same objects in the same class order; anything else is an error that names the difference.
    One exception: a network with the amodal head may start from one without it; that head alone starts
    from its initialisation.
    """
    from pvit6d.models.checkpoint import load_checkpoint

    ckpt = load_checkpoint(path)
    adds_head = model.config.amodal_head and not ckpt.config.amodal_head
    ignored = {"drop_path_rate"} | ({"amodal_head"} if adds_head else set())
    mine = {k: v for k, v in dataclasses.asdict(model.config).items() if k not in ignored}
    theirs = {k: v for k, v in dataclasses.asdict(ckpt.config).items() if k not in ignored}
    if mine != theirs:
        diff = {k: (theirs.get(k), mine.get(k)) for k in mine if mine[k] != theirs.get(k)}
        raise ValueError(f"init_checkpoint {path}: its network differs from this config's "
                         f"(field: (checkpoint, config)) {diff}")
    ids, wanted = [o["id"] for o in ckpt.objects], [o["id"] for o in objects]
    if ids != wanted:
        raise ValueError(f"init_checkpoint {path}: its objects {ids} are not this config's {wanted} (same ids, "
                         "same order)")
    missing, unexpected = model.load_state_dict(ckpt.model.state_dict(), strict=not adds_head)
    if adds_head and (unexpected or any(not k.startswith("amodal_head.") for k in missing)):
        raise ValueError(f"init_checkpoint {path}: weights that do not fit beside the new amodal head: "
                         f"missing {missing[:5]}, unexpected {unexpected[:5]}")


def load_init_weights(model: PViT6D, path: str) -> None:
    """Start the backbone from MViTv2 ImageNet weights in a local file (timm or facebookresearch layout)."""
    from pvit6d.models.foreign_keys import load_backbone_weights

    load_backbone_weights(model.backbone, path)


# -- loops -----------------------------------------------------------------------------------
def _to(batch: dict[str, Any], device: torch.device) -> dict[str, Any]:
    return {k: v.to(device, non_blocking=True) for k, v in batch.items()}


def epoch_indices(n: int, epoch: int, cfg: TrainConfig, rank: int, world: int) -> list[int]:
    """This rank's sample indices for an epoch: a seeded permutation, cut to epoch_size, split by rank.

    `epoch` is the data epoch (the training epoch plus cfg.data_epoch_offset).
    """
    perm = np.random.default_rng([cfg.seed, 104729, epoch]).permutation(n)
    size = cfg.epoch_size or n
    reps = math.ceil(size / n)
    perm = np.concatenate([np.random.default_rng([cfg.seed, 104729, epoch, r]).permutation(n) if r else perm
                           for r in range(reps)])[:size]
    per_rank = len(perm) // world
    return perm[rank * per_rank:(rank + 1) * per_rank].tolist()


def _autocast(device: torch.device, dtype: torch.dtype) -> Any:
    return torch.autocast(device.type, dtype=torch.bfloat16, enabled=dtype == torch.bfloat16)


@torch.no_grad()
def validate(model: PViT6D, loss_fn: PoseLoss, loader: DataLoader, registry: ObjectRegistry, device: torch.device,
             dtype: torch.dtype, world: int) -> dict[str, float]:
    """Validation loss, ADD(-S) recall at 0.1 d and mean 3D IoU over positive samples (and, with the amodal
    head, its mean L1 error per side, in visible box sides)."""
    model.eval()
    cfg = model.config
    sums = torch.zeros(6, dtype=torch.float64)  # loss, n_batches, successes, n_pos, iou, amodal L1
    for batch in loader:
        batch = _to(batch, device)
        with _autocast(device, dtype):
            out = model(batch["image"], batch["obj_index"])
        _, parts, extra = loss_fn(out, batch, cfg.input_size, cfg.z_mode, cfg.allocentric)
        geometry = CropGeometry(*(batch[k].cpu() for k in ("cam_K", "center", "side", "focal", "diameter")))
        R, t = decode_poses(out.rot6d.float().cpu(), out.gamma.float().cpu(), geometry, cfg.input_size, cfg.z_mode,
                            cfg.allocentric)
        sums[0] += parts["loss"]
        sums[1] += 1
        for b in torch.nonzero(batch["positive"].cpu()).flatten().tolist():
            obj = registry[registry.obj_id(int(batch["target_index"][b]))]
            err = add_or_adds_error(R[b].numpy(), t[b].numpy(), batch["R"][b].cpu().double().numpy(),
                                    batch["t"][b].cpu().numpy(), obj.points, obj.symmetric)
            sums[2] += float(err < RECALL_DIAMETER_FRACTION * obj.diameter)
            sums[3] += 1
            sums[4] += float(extra["iou"][b])
        if out.amodal is not None:  # mean over the sides, summed over the positives
            amodal_err = (out.amodal.float() - batch["amodal"]).abs().mean(-1)
            sums[5] += float(amodal_err[batch["positive"]].sum())
    if world > 1:
        dist.all_reduce(sums)
    model.train()
    n_pos = max(float(sums[3]), 1.0)
    metrics = {"val_loss": float(sums[0] / max(float(sums[1]), 1.0)), "val_add_s_recall": float(100 * sums[2] / n_pos),
               "val_iou": float(sums[4] / n_pos), "val_positives": int(sums[3])}
    if cfg.amodal_head:
        metrics["val_amodal_l1"] = float(sums[5] / n_pos)
    return metrics


def _rank_digests(model: torch.nn.Module, world: int) -> list[str]:
    """SHA-256 of every rank's parameters (all ranks must agree under DDP); gathered on all ranks."""
    h = hashlib.sha256()
    for p in model.parameters():
        h.update(p.detach().cpu().contiguous().float().numpy().tobytes())
    digests: list[Any] = [None] * world
    dist.all_gather_object(digests, h.hexdigest())
    return digests


def _past_budget(started: float, minutes: float, world: int) -> bool:
    """Whether the time budget is spent; under DDP the ranks decide together (any rank past it stops all)."""
    over = torch.tensor(float(time.monotonic() - started >= 60 * minutes))
    if world > 1:
        dist.all_reduce(over, op=dist.ReduceOp.MAX)
    return bool(over)


def _log(out_dir: Path, record: dict[str, Any]) -> None:
    with open(out_dir / "log.jsonl", "a") as f:
        f.write(json.dumps(record) + "\n")


def _progress(iterable: Any, total: int, enabled: bool, desc: str) -> Iterator[Any]:
    if not enabled:
        yield from iterable
        return
    from tqdm import tqdm

    yield from tqdm(iterable, total=total, desc=desc, dynamic_ncols=True, file=sys.stderr)


def train(cfg: TrainConfig) -> Path:
    """Run (or resume) training; returns the folder of the best checkpoint."""
    if cfg.init_checkpoint and cfg.init_weights:
        raise ValueError("give init_checkpoint (a PViT-6D checkpoint) or init_weights (MViTv2 ImageNet), not both")
    if cfg.data_epoch_offset < 0:
        raise ValueError(f"data_epoch_offset must be >= 0, got {cfg.data_epoch_offset}")
    if cfg.amodal_head_only and not (cfg.amodal_head and cfg.init_checkpoint):
        raise ValueError("amodal_head_only trains the amodal head alone on a trained network: it needs "
                         "amodal_head = true and an init_checkpoint")
    rank, world, device = setup_distributed()
    out_dir = Path(cfg.out_dir)
    torch.manual_seed(cfg.seed)
    registry = build_registry(cfg)
    objects_meta = registry.to_metadata()
    mcfg = model_config(cfg, len(registry))
    model = PViT6D(mcfg).to(device)
    latest = read_pointer(out_dir)
    if latest is None:  # a new run: its starting weights, checked before the datasets are indexed
        if cfg.init_checkpoint:
            load_init_checkpoint(model, cfg.init_checkpoint, objects_meta)
        elif cfg.init_weights:
            load_init_weights(model, cfg.init_weights)
    prepare_stem(model, cfg, new_run=latest is None)
    if cfg.amodal_head_only:  # every other weight stays the init_checkpoint's (the stem's BatchNorms run in eval)
        for name, p in model.named_parameters():
            p.requires_grad_(name.startswith("amodal_head."))
    pre = Preprocessing.for_model(mcfg)
    train_set, val_set = build_datasets(cfg, registry, pre)
    loss_fn = PoseLoss(registry, cfg.loss).to(device)
    dtype = resolve_dtype(device, cfg.precision)
    local_batch = max(1, cfg.batch_size // world)
    steps_per_epoch = max(1, len(epoch_indices(len(train_set), 0, cfg, 0, world)) // local_batch)
    total_steps = steps_per_epoch * cfg.epochs
    warmup_steps = max(1, int(cfg.warmup_epochs * steps_per_epoch))
    optimizer = torch.optim.AdamW(param_groups(model, cfg.weight_decay, cfg.lr, cfg.stem_lr_scale, cfg.amodal_lr_scale),
                                  lr=cfg.lr)
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda s: lr_factor(s, warmup_steps, total_steps))

    state = {"epoch": 0, "step": 0, "best_metric": -1.0, "best_epoch": -1, "bad_epochs": 0, "history": []}
    if latest is not None:
        _load_model_weights(model, latest)
        state = load_training_state(latest, optimizer)
        scheduler.last_epoch = state["step"]
        for g, base in zip(optimizer.param_groups, scheduler.base_lrs, strict=True):
            g["lr"] = base * lr_factor(state["step"], warmup_steps, total_steps)
        if rank == 0:
            print(f"resuming from {latest} (epoch {state['epoch']}, step {state['step']})", file=sys.stderr)
    if rank == 0:
        out_dir.mkdir(parents=True, exist_ok=True)
        (out_dir / "config.json").write_text(json.dumps(config_to_dict(cfg), indent=2) + "\n")
    embed = model.backbone.patch_embed
    if getattr(embed, "frozen_stages", 0) > 0:
        embed.fuse_batchnorms()  # its final weights are loaded: the frozen stages run folded (1.9x faster)
    net = DistributedDataParallel(model) if world > 1 else model
    val_idx = list(range(rank, len(val_set), world))
    val_loader = DataLoader(Subset(val_set, val_idx), batch_size=local_batch, num_workers=cfg.workers)
    started = time.monotonic()

    model.train()
    stop = False
    while state["epoch"] < cfg.epochs and not stop:
        epoch = state["epoch"]
        data_epoch = epoch + cfg.data_epoch_offset
        train_set.set_epoch(data_epoch)
        idx = epoch_indices(len(train_set), data_epoch, cfg, rank, world)
        loader = DataLoader(Subset(train_set, idx), batch_size=local_batch, shuffle=False, drop_last=True,
                            num_workers=cfg.workers, persistent_workers=False)
        t0, sums, n = time.time(), {}, 0
        for batch in _progress(loader, len(idx) // local_batch, cfg.progress and rank == 0, f"epoch {epoch}"):
            batch = _to(batch, device)
            with _autocast(device, dtype):
                out = net(batch["image"], batch["obj_index"])
            loss, parts, _ = loss_fn(out, batch, mcfg.input_size, mcfg.z_mode, mcfg.allocentric)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            grad_norm = torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
            optimizer.step()
            scheduler.step()
            state["step"] += 1
            n += 1
            for k, v in parts.items():
                sums[k] = sums.get(k, 0.0) + v
            if rank == 0 and state["step"] % cfg.log_every == 0:
                _log(out_dir, {"step": state["step"], "epoch": epoch, "lr": optimizer.param_groups[0]["lr"],
                               "grad_norm": float(grad_norm), **parts})
            if cfg.max_steps and state["step"] >= cfg.max_steps:
                stop = True
                break
            if cfg.max_minutes and _past_budget(started, cfg.max_minutes, world):
                if rank == 0:
                    print(f"time budget of {cfg.max_minutes} minutes reached at step {state['step']}", file=sys.stderr)
                stop = True
                break
        train_parts = {f"train_{k}": v / max(n, 1) for k, v in sums.items()}
        metrics = validate(model, loss_fn, val_loader, registry, device, dtype, world)
        state["epoch"] = epoch + 1
        improved = metrics["val_add_s_recall"] > state["best_metric"]
        if improved:
            state.update(best_metric=metrics["val_add_s_recall"], best_epoch=epoch, bad_epochs=0)
        else:
            state["bad_epochs"] += 1
        record = {"epoch": epoch, "step": state["step"], "seconds": round(time.time() - t0, 1), **train_parts,
                  **metrics}
        if world > 1:
            record["rank_weight_digests"] = _rank_digests(model, world)
        state["history"].append(record)
        if rank == 0:
            _log(out_dir, record)
            folder = out_dir / f"epoch-{epoch:04d}"
            _save_epoch(folder, model, optimizer, state, objects_meta, pre, cfg)
            _write_pointer(out_dir, LATEST, folder.name)
            if improved:
                _write_pointer(out_dir, BEST, folder.name)
            _prune(out_dir, cfg.keep_checkpoints)
            plot_curves(state["history"], out_dir / "loss_curves.png")
            print(json.dumps(record), file=sys.stderr)
        if state["bad_epochs"] >= cfg.patience:
            if rank == 0:
                print(f"early stopping: no improvement for {cfg.patience} epochs", file=sys.stderr)
            stop = True
        if world > 1:
            dist.barrier()
    return read_pointer(out_dir, BEST) or out_dir


def _save_epoch(folder: Path, model: PViT6D, optimizer: torch.optim.Optimizer, state: dict[str, Any],
                objects: list[dict[str, Any]], pre: Preprocessing, cfg: TrainConfig) -> None:
    """Write an epoch folder completely under a temporary name, then rename it into place."""
    tmp = folder.with_name(f".{folder.name}.tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    extra = {"name": cfg.name, "training": {"epoch": state["epoch"] - 1, "step": state["step"],
                                             "metrics": state["history"][-1], "config": config_to_dict(cfg)}}
    save_checkpoint(tmp, model, objects, pre, extra=extra)
    save_training_state(tmp, optimizer, state)
    shutil.rmtree(folder, ignore_errors=True)
    os.replace(tmp, folder)


def _prune(out_dir: Path, keep: int) -> None:
    """Remove old epoch folders, keeping the newest `keep` and the best."""
    protected = {p.name for p in (read_pointer(out_dir, LATEST), read_pointer(out_dir, BEST)) if p}
    folders = sorted(p for p in out_dir.glob("epoch-*") if p.is_dir())
    for p in folders[:-keep] if keep > 0 else folders:
        if p.name not in protected:
            shutil.rmtree(p, ignore_errors=True)


def add_train_arguments(p: Any) -> None:
    p.add_argument("config", help="training config (JSON or TOML); then --key=value overrides, e.g. --epochs=20")


def run_train(args: Any) -> int:
    cfg = load_config(args.config, getattr(args, "overrides", ()))
    best = train(cfg)
    if int(os.environ.get("RANK", "0")) == 0:
        print(f"best checkpoint: {best}")
    if dist.is_initialized():
        dist.barrier()  # no rank tears the group down while another still talks to it (gloo aborts then)
        dist.destroy_process_group()
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """`python -m pvit6d.training.train CONFIG [--key=value ...]` (what torchrun runs): `pvit6d train`'s
    arguments and exit codes, without the command line above this module."""
    parser = argparse.ArgumentParser(prog="python -m pvit6d.training.train", description=__doc__.splitlines()[0])
    add_train_arguments(parser)
    args, overrides = parser.parse_known_args(argv)
    try:
        return run_train(argparse.Namespace(**vars(args), overrides=overrides))
    except KeyboardInterrupt:
        return 130
    except (ValueError, FileNotFoundError, OSError) as exc:  # as `pvit6d train` reports them
        parser.exit(2, f"pvit6d train: error: {exc}\n")


if __name__ == "__main__":
    sys.exit(main())
