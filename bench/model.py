"""Benchmark the PViT-6D network (MViTv2 backbone) against timm's MViTv2 measured in the same run.

Inference (per variant s, b): parameters, GFLOPs per RoI (torch.utils.flop_counter), RoIs/s at
batch 1, 8, 32 in fp32 and bf16 for ours and timm's mvitv2_small / mvitv2_base, with ratios (by default
bf16 only where the device has bf16 units: on a CPU without them it is emulated and several times slower).
  ours fp32   : the model in fp32
  ours bf16   : the model cast to bf16 (module.to(torch.bfloat16), bf16 input)
  ours autocast: fp32 model under torch.autocast(bfloat16)
  timm fp32 / timm bf16 (= torch.autocast(bfloat16), timm's own recipe)
Training (the CPU variants, default xxs, xs and lite0 at 128 px): fwd + bwd + AdamW step, batch 32, in fp32
and under bf16 autocast (where the device has bf16 units): the speed of the training recipes.

Timings are the best of --repeats runs, contenders interleaved run by run, after one warm-up:
this machine is shared, and interleaving exposes ours and timm to the same load.

    python bench/model.py                 # a few minutes on 2 cores
    python bench/model.py --quick         # tiny run (used by the tests)
    python bench/model.py --json out.json --threads 2 --device cpu
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import sys
import time
from collections.abc import Callable
from functools import cache, partial
from pathlib import Path
from typing import Any

import torch

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:  # `python bench/model.py` from anywhere
    sys.path.insert(0, str(REPO))

from bench.md_section import replace_section  # noqa: E402
from pvit6d.device import supports_bf16  # noqa: E402
from pvit6d.models.mvitv2 import VARIANTS  # noqa: E402
from pvit6d.models.pvit6d import create_model  # noqa: E402
from pvit6d.training.config import TrainConfig, load_config  # noqa: E402
from pvit6d.training.train import prepare_stem  # noqa: E402

MODEL_BEGIN, MODEL_END = "<!-- model-bench:begin -->", "<!-- model-bench:end -->"
PAPER_PARAMS_M = {"s": 31.8, "b": 52.2, "l": 213.6}  # PViT-6D paper, Table 1
TARGETS = {"fp32": 1.0, "bf16": 1.5}  # ours / timm at batch 8 (issue: PViT-6D-s vs mvitv2_small)
TIMM_NAMES = {"s": "mvitv2_small", "b": "mvitv2_base", "l": "mvitv2_large", "t": "mvitv2_tiny"}
NUM_PREFIX = 3
NUM_OBJECTS = 8


def make_ours(variant: str, img_size: int | None = None) -> tuple[torch.nn.Module, Callable, str]:
    """The whole PViT-6D network (backbone, 3 pose tokens, SCIT, heads) with random weights.

    Returns (module, forward(images) -> output tensor(s), description).
    """
    size = img_size or VARIANTS[variant].img_size
    model = create_model(variant, NUM_OBJECTS, input_size=size)

    def forward(images: torch.Tensor) -> Any:
        obj = torch.arange(images.shape[0], device=images.device) % NUM_OBJECTS
        return model(images, obj)

    return model, forward, "PViT-6D (backbone + 3 tokens + heads)"


def synchronize(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def race(contenders: dict[str, Callable[[], Any]], repeats: int, device: torch.device) -> dict[str, float]:
    """Best wall time (s) of each contender over `repeats` interleaved runs, after one warm-up each."""
    for fn in contenders.values():
        fn()
    synchronize(device)
    best = {name: float("inf") for name in contenders}
    for _ in range(repeats):
        for name, fn in contenders.items():
            start = time.perf_counter()
            fn()
            synchronize(device)
            best[name] = min(best[name], time.perf_counter() - start)
    return best


def cpu_sdpa_flops(q_shape, k_shape, v_shape, *args, out_shape=None, **kwargs) -> int:
    """FLOPs of the CPU flash-attention kernel (absent from FlopCounterMode's table): 2 matmuls."""
    b, h, lq, e = q_shape
    lk, ev = k_shape[2], v_shape[3]
    return 2 * b * h * lq * lk * e + 2 * b * h * lq * lk * ev


def gflops(fn: Callable[[torch.Tensor], Any], images: torch.Tensor) -> float:
    """GFLOPs (multiply and add counted separately) of one call on a batch of one."""
    from torch.utils.flop_counter import FlopCounterMode

    mapping = {torch.ops.aten._scaled_dot_product_flash_attention_for_cpu: cpu_sdpa_flops}
    counter = FlopCounterMode(display=False, custom_mapping=mapping)
    with torch.inference_mode(), counter:
        fn(images)
    return counter.get_total_flops() / 1e9


def n_params(module: torch.nn.Module, skip_prefix: str | None = None) -> float:
    return sum(p.numel() for n, p in module.named_parameters() if not (skip_prefix and n.startswith(skip_prefix))) / 1e6


def inference_rows(variant: str, args: argparse.Namespace, device: torch.device) -> list[dict[str, Any]]:
    """One variant: parameters, GFLOPs, and the fp32 / bf16 race against timm at every batch size."""
    import timm

    torch.manual_seed(0)
    size = VARIANTS[variant].img_size
    ours, ours_fn, what = make_ours(variant)
    ours = ours.eval().to(device)
    ours16, ours16_fn, _ = make_ours(variant)
    ours16.load_state_dict(ours.state_dict())
    ours16 = ours16.eval().to(device=device, dtype=torch.bfloat16)
    ref = timm.create_model(TIMM_NAMES[variant]).eval().to(device)
    one = torch.randn(1, 3, size, size, device=device)
    on_cpu = device.type == "cpu"  # the flop counter runs the model once more; skip it on GPUs
    info = {
        "variant": variant,
        "ours": what,
        "params_ours_M": n_params(ours),
        "params_backbone_M": n_params(ours.backbone) if hasattr(ours, "backbone") else n_params(ours),
        "params_timm_M": n_params(ref),
        "params_timm_no_head_M": n_params(ref, "head."),
        "gflops_ours": gflops(ours_fn, one) if on_cpu else float("nan"),
        "gflops_timm": gflops(ref, one) if on_cpu else float("nan"),
    }
    print(
        f"\n[{variant}] ours = {what}: {info['params_ours_M']:.2f} M params "
        f"(backbone {info['params_backbone_M']:.2f} M); timm {TIMM_NAMES[variant]}: "
        f"{info['params_timm_M']:.2f} M ({info['params_timm_no_head_M']:.2f} M without head)\n"
        f"     GFLOPs per RoI (FlopCounterMode, mul+add = 2; halve for the papers' MAC 'FLOPs'): "
        f"ours {info['gflops_ours']:.2f}, timm {info['gflops_timm']:.2f}"
    )

    def under_autocast(fn: Callable[[torch.Tensor], Any], x: torch.Tensor) -> Callable[[], Any]:
        def run() -> Any:
            with torch.autocast(device.type, dtype=torch.bfloat16):
                return fn(x)

        return run

    rows = []
    print(f"  {'batch':>5} {'dtype':>5} {'ours RoIs/s':>12} {'timm RoIs/s':>12} {'ratio':>6}  {'ours autocast':>13}")
    for batch in args.batches:
        images = torch.randn(batch, 3, size, size, device=device)
        images16 = images.bfloat16()
        timings = {}
        with torch.inference_mode():
            if "fp32" in args.precisions:
                timings["fp32"] = race({"ours": partial(ours_fn, images), "timm": partial(ref, images)},
                                       args.repeats, device)
            if "bf16" in args.precisions:
                contenders = {
                    "ours": partial(ours16_fn, images16),
                    "timm": under_autocast(ref, images),
                    "ours_ac": under_autocast(ours_fn, images),
                }
                timings["bf16"] = race(contenders, args.repeats, device)
        for dtype, t in timings.items():
            row = dict(info, batch=batch, dtype=dtype, ours_rois_s=batch / t["ours"], timm_rois_s=batch / t["timm"])
            row["ratio"] = row["ours_rois_s"] / row["timm_rois_s"]
            extra = f"{'':>13}"
            if "ours_ac" in t:
                row["ours_autocast_rois_s"] = batch / t["ours_ac"]
                extra = f"{row['ours_autocast_rois_s']:>13.1f}"
            rows.append(row)
            print(f"  {batch:>5} {dtype:>5} {row['ours_rois_s']:>12.1f} {row['timm_rois_s']:>12.1f} "
                  f"{row['ratio']:>5.2f}x  {extra}")
    return rows


def training_row(variant: str, size: int, precision: str, args: argparse.Namespace,
                 device: torch.device) -> dict[str, Any]:
    """RoIs/s of full training steps (fwd + bwd + AdamW) in fp32 or under bf16 autocast."""
    torch.manual_seed(0)
    model, fn, _ = make_ours(variant, size)
    prepare_stem(model, last_stage_config(), new_run=False)  # a hybrid's stem frozen as the chain's last stage has it
    model = model.train().to(device)
    opt = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=1e-4)
    images = torch.randn(args.train_batch, 3, size, size, device=device)

    def step() -> None:
        opt.zero_grad(set_to_none=True)
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=precision == "bf16"):
            out = fn(images)
        loss = sum(o.float().square().mean() for o in (out if isinstance(out, tuple) else (out,)) if o is not None)
        loss.backward()
        opt.step()

    t = race({"step": step}, args.train_repeats, device)["step"]
    return {"variant": variant, "input": size, "precision": precision, "batch": args.train_batch,
            "params_M": n_params(model), "train_rois_s": args.train_batch / t}


@cache
def last_stage_config() -> TrainConfig:
    """The default chain's last stage (pvit6d/configs/default_stageN.toml with the highest N): how it trains a
    hybrid's pretrained stem (stem_lr_scale, stem_frozen_stages)."""
    configs = REPO / "pvit6d" / "configs"
    last = max(configs.glob("default_stage*.toml"), key=lambda p: int(p.stem.removeprefix("default_stage")))
    return load_config(last, [])


def bench_training(args: argparse.Namespace, device: torch.device) -> list[dict[str, Any]]:
    rows = []
    print(f"\nTraining step (fwd + bwd + AdamW), batch {args.train_batch}, {NUM_PREFIX} prefix tokens")
    print(f"  {'variant':>7} {'input':>5} {'dtype':>5} {'params M':>8} {'RoIs/s':>8} {'RoIs/hour':>10}")
    for variant in args.train_variants:
        for size in args.train_sizes:
            for precision in args.train_precisions:
                row = training_row(variant, size, precision, args, device)
                rows.append(row)
                print(f"  {variant:>7} {size:>5} {precision:>5} {row['params_M']:>8.2f} {row['train_rois_s']:>8.1f} "
                      f"{row['train_rois_s'] * 3600:>10.0f}")
    return rows


def markdown(result: dict[str, Any], flags: str) -> str:
    """The BENCHMARKS.md section: machine, parameters, GFLOPs, the race against timm, training speed."""
    cpu = platform.processor() or platform.machine()
    lines = ["## Model benchmark (`bench/model.py`)", "",
             f"Regenerate with `python bench/model.py {flags}`. Run of "
             f"{datetime.datetime.now(datetime.timezone.utc).isoformat(timespec='seconds')} on "
             f"{os.cpu_count()} cores ({cpu}), device {result['device']}, {result['threads']} torch thread(s), "
             f"torch {result['torch']}; load average {os.getloadavg()[0]:.2f} at the end. Ours is the whole "
             "PViT-6D network (backbone, 3 pose tokens, SCIT, heads) with random weights; timm's is its "
             "mvitv2 of the same size with its classifier. Best of interleaved runs."]
    rows = result.get("inference", [])
    for variant in dict.fromkeys(r["variant"] for r in rows):
        vr = [r for r in rows if r["variant"] == variant]
        r0 = vr[0]
        paper = PAPER_PARAMS_M.get(variant)
        lines += ["", f"### {variant}: parameters and speed against timm `{TIMM_NAMES[variant]}`", "",
                  f"Parameters: ours {r0['params_ours_M']:.2f} M (backbone {r0['params_backbone_M']:.2f} M), "
                  f"timm {r0['params_timm_M']:.2f} M ({r0['params_timm_no_head_M']:.2f} M without its head)"
                  + (f", paper {paper} M ({(r0['params_ours_M'] / paper - 1) * 100:+.1f} %)" if paper else "")
                  + f". GFLOPs per RoI (multiply and add counted apart): ours {r0['gflops_ours']:.2f}, "
                  f"timm {r0['gflops_timm']:.2f}.", "",
                  "| batch | dtype | ours RoIs/s | timm RoIs/s | ours / timm | target |", "|---|---|---|---|---|---|"]
        for r in vr:
            target = TARGETS[r["dtype"]] if (variant == "s" and r["batch"] == 8) else None
            met = "" if target is None else f">= {target} ({'met' if r['ratio'] >= target else '**missed**'})"
            lines.append(f"| {r['batch']} | {r['dtype']} | {r['ours_rois_s']:.1f} | {r['timm_rois_s']:.1f} | "
                         f"{r['ratio']:.2f} | {met} |")
        if any(r["dtype"] == "bf16" for r in vr):
            lines += ["", "bf16: ours cast to bf16, timm under bf16 autocast (its own recipe)."]
        else:
            lines += ["", "fp32 only: the device has no bf16 units (`pvit6d.device.supports_bf16`), where bf16 is "
                      "emulated and several times slower than fp32; `--precisions fp32,bf16` measures it anyway."]
    train = result.get("training", [])
    if train:
        lines += ["", f"### Training speed (fwd + bwd + AdamW, batch {train[0]['batch']}; bf16 = autocast)", ""]
        if any(VARIANTS[r["variant"]].stem != "conv" for r in train):
            lines += ["Hybrid variants (lite0) with the first stages of their pretrained stem frozen, as the "
                      "default chain's last stage trains them.", ""]
        lines += ["| variant | input | precision | params M | RoIs/s | RoIs per hour |", "|---|---|---|---|---|---|"]
        lines += [f"| {r['variant']} | {r['input']} | {r['precision']} | {r['params_M']:.2f} | "
                  f"{r['train_rois_s']:.1f} | {r['train_rois_s'] * 3600:.0f} |" for r in train]
    return "\n".join(lines) + "\n"


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="tiny run (t, batch 1)")
    parser.add_argument("--variants", default="s,b", help="comma list for the inference table")
    parser.add_argument("--batches", default="1,8,32")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--train-variants", default="xxs,xs,lite0")
    parser.add_argument("--train-sizes", default="128")
    parser.add_argument("--precisions", default="auto",
                        help="fp32 and/or bf16 for the inference table; auto: fp32, and bf16 where the device "
                             "has bf16 units")
    parser.add_argument("--train-precisions", default="auto", help="fp32 and/or bf16 (autocast); auto as above")
    parser.add_argument("--train-batch", type=int, default=32)
    parser.add_argument("--train-repeats", type=int, default=2)
    parser.add_argument("--no-train", action="store_true", help="skip the training table")
    parser.add_argument("--no-infer", action="store_true", help="skip the inference table")
    parser.add_argument("--threads", type=int, default=None, help="torch.set_num_threads (default: torch's)")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--json", type=Path, default=None, help="also write all rows as JSON here")
    parser.add_argument("--write-md", type=Path, default=None, metavar="BENCHMARKS.md",
                        help="replace the model section of this Markdown file with the figures")
    args = parser.parse_args(argv)
    if args.quick:
        args.variants, args.batches, args.repeats = "t", "1", 1
        args.train_variants, args.train_sizes, args.train_batch, args.train_repeats = "xxs", "128", 2, 1
    args.variants = [v for v in args.variants.split(",") if v]
    args.batches = [int(b) for b in args.batches.split(",")]
    args.train_variants = [v for v in args.train_variants.split(",") if v]
    args.train_sizes = [int(s) for s in args.train_sizes.split(",")]
    for name in ("precisions", "train_precisions"):
        chosen = [p for p in getattr(args, name).split(",") if p]
        if chosen != ["auto"] and (not chosen or set(chosen) - {"fp32", "bf16"}):
            parser.error(f"--{name.replace('_', '-')} takes auto, or fp32 and/or bf16, got {getattr(args, name)}")
        setattr(args, name, chosen)
    unknown = [v for v in args.variants if v not in TIMM_NAMES] + [v for v in args.train_variants if v not in VARIANTS]
    if unknown:
        parser.error(f"unknown variant(s) {unknown}; inference needs one of {sorted(TIMM_NAMES)}, "
                     f"training one of {sorted(VARIANTS)}")
    return args


def resolve_precisions(chosen: list[str], device: torch.device) -> list[str]:
    """["auto"] -> fp32, plus bf16 where the device has bf16 units; anything else as given."""
    if chosen == ["auto"]:
        return ["fp32", "bf16"] if supports_bf16(device) else ["fp32"]
    return chosen


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    args.precisions = resolve_precisions(args.precisions, device)
    args.train_precisions = resolve_precisions(args.train_precisions, device)
    print(f"torch {torch.__version__}, device {device}, {torch.get_num_threads()} threads"
          + (f", {torch.cuda.get_device_name(device)}" if device.type == "cuda" else ""))
    result: dict[str, Any] = {"device": str(device), "threads": torch.get_num_threads(), "torch": torch.__version__}
    if not args.no_infer:
        result["inference"] = [row for variant in args.variants for row in inference_rows(variant, args, device)]
    if not args.no_train:
        result["training"] = bench_training(args, device)
    if args.json:
        args.json.write_text(json.dumps(result, indent=1))
        print(f"\nwrote {args.json}")
    if args.write_md:
        flags = list(argv if argv is not None else sys.argv[1:])
        if "--json" in flags:  # a local output path, not part of how the figures were made
            del flags[flags.index("--json"):flags.index("--json") + 2]
        replace_section(args.write_md, MODEL_BEGIN, MODEL_END, markdown(result, " ".join(flags)))
        print(f"wrote the model section of {args.write_md}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
