"""Service benchmark: the pose service against its engine alone, against itself with batching off, and
against a peer (the same PoseEstimator served by LitServe), all measured in the same run with the same
load generator and the same requests.

    python bench/service.py                                  # ~7 min on 2 CPU cores
    python bench/service.py --write-md BENCHMARKS.md         # also rewrite the service sections
    python bench/service.py --device cuda --json out.json    # on a GPU machine
    python bench/service.py --quick                          # tiny run (the tests use it)

What runs, in order:
1. engine only: PoseEstimator.predict on prepared RoIs at batch 1, 8 and max_batch_rois (the ceiling);
2. the service (`python -m service`, a subprocess) and the LitServe peer (bench/litserve_peer.py)
   started side by side; closed-loop load (concurrency 1..32) on service REST, service gRPC and
   LitServe, one at a time while the others idle: each one's saturating concurrency and capacity;
3. open-loop load (Poisson arrivals) at the same offered RoIs/s on all three, as fractions of the lower
   of the service's and LitServe's capacity (so 0.7 is "70 % of capacity" for both), plus 1.5x;
4. --rounds paired rounds: the engine alone, every target at its saturating level, and service REST and
   LitServe at the 70 % point, back to back; the ratios are medians of the per-round ratios, so each
   compares figures taken under the same load (the machine may be shared);
5. the service again with batching off (max_batch_rois=1), closed loop at the saturating concurrency.
Requests: 640x480 JPEG scenes, 1 to 8 detections each (uniform). Latencies are end to end at the
client (open loop: from the scheduled arrival). The load average at start and end is recorded: on a
shared machine the figures are noisy.

The model: --checkpoint, else the bundled default model (pvit6d/weights/default), else a random-weight
PViT-6D of --random-variant (same architecture and cost as a trained one; weights do not change speed).
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import datetime
import json
import os
import platform
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:  # `python bench/service.py` from anywhere
    sys.path.insert(0, str(REPO))

from bench import servers  # noqa: E402
from bench.load_generator import (  # noqa: E402
    OK,
    GrpcTarget,
    HttpTarget,
    Outcome,
    Payload,
    closed_loop,
    freeze_gc,
    make_payloads,
    open_loop,
    summarize,
)
from bench.service_report import markdown, median, plot, print_ratios, targets_met, write_md  # noqa: E402

# -- setup --------------------------------------------------------------------------------------


def machine_info(device: str) -> dict[str, Any]:
    cpu = platform.processor() or "unknown"
    with contextlib.suppress(OSError, StopIteration):
        cpu = next(ln.split(":", 1)[1].strip() for ln in Path("/proc/cpuinfo").read_text().splitlines()
                   if ln.startswith("model name"))
    import torch

    info = {"cores": len(os.sched_getaffinity(0)), "cpu": cpu, "python": platform.python_version(),
            "torch": torch.__version__, "device": device}
    if device.startswith("cuda"):
        info["gpu"] = torch.cuda.get_device_name(0)
    return info


def random_checkpoint(directory: Path, variant: str, input_size: int | None, n_objects: int = 8) -> Path:
    """A random-weight PViT-6D of `variant` for `n_objects` box-shaped objects (ids 1..n)."""
    import torch

    from pvit6d.models.checkpoint import save_checkpoint
    from pvit6d.models.pvit6d import create_model
    from pvit6d.objects import ObjectInfo, ObjectRegistry

    torch.manual_seed(0)
    objects = ObjectRegistry([ObjectInfo(obj_id=i, name=f"box_{i}", diameter=100.0 + 5 * i,
                                         extent=(80.0, 50.0 + i, 30.0), box_min=(-40.0, -25.0 - i / 2, -15.0))
                              for i in range(1, n_objects + 1)])
    kwargs = {} if input_size is None else {"input_size": input_size}
    model = create_model(variant, num_objects=len(objects), **kwargs)
    return save_checkpoint(directory, model, objects.to_metadata(), extra={"name": f"random-{variant}"})


def resolve_checkpoint(args: argparse.Namespace, workdir: Path) -> tuple[Path, str]:
    from pvit6d.inference import DEFAULT_CHECKPOINT

    if args.checkpoint is not None:
        return args.checkpoint, f"checkpoint {args.checkpoint}"
    if (DEFAULT_CHECKPOINT / "model.json").is_file() and not args.quick:
        return DEFAULT_CHECKPOINT, "the bundled default model (pvit6d/weights/default)"
    variant, _, size = args.random_variant.partition("@")
    path = random_checkpoint(workdir / "checkpoint", variant, int(size) if size else None)
    return path, f"random-weight PViT-6D {args.random_variant} (no bundled default model yet)"


# -- engine only --------------------------------------------------------------------------------


class EngineOnly:
    """The engine alone: PoseEstimator.predict on prepared RoIs (from the benchmark's own requests)."""

    def __init__(self, checkpoint: Path, args: argparse.Namespace, payloads: list[Payload]) -> None:
        import base64

        import cv2
        import numpy as np
        import torch

        from pvit6d.inference import Detection, PoseEstimator

        if args.torch_threads:
            torch.set_num_threads(args.torch_threads)
        self.torch = torch
        self.est = PoseEstimator.from_checkpoint(checkpoint, device=args.device, precision=args.precision)
        self.rois: list[Any] = []
        t_prepare, n = 0.0, 0
        for p in payloads[:16]:
            body = json.loads(p.rest_body)
            t0 = time.perf_counter()
            bgr = cv2.imdecode(np.frombuffer(base64.b64decode(body["image_base64"]), np.uint8), cv2.IMREAD_COLOR)
            cam = body["camera"]
            K = np.array([[cam["fx"], 0, cam["cx"]], [0, cam["fy"], cam["cy"]], [0, 0, 1.0]])
            got, _ = self.est.prepare(np.ascontiguousarray(bgr[:, :, ::-1]), K,
                                      [Detection(d["obj_id"], tuple(d["bbox"])) for d in body["detections"]])
            t_prepare += time.perf_counter() - t0
            n += len(got)
            self.rois.extend(got)
        self.prepare_ms_per_roi = 1000 * t_prepare / max(n, 1)
        self.est.warmup(tuple(sorted({1, 8, args.max_batch_rois})))

    def _sync(self) -> None:
        if self.est.device.type == "cuda":
            self.torch.cuda.synchronize()

    def rois_per_s(self, batch_size: int, seconds: float) -> float:
        batch = (self.rois * (batch_size // len(self.rois) + 1))[:batch_size]
        self.est.predict(batch)
        self._sync()
        n, t0 = 0, time.perf_counter()
        while time.perf_counter() - t0 < seconds or n < 3:
            self.est.predict(batch)
            n += 1
        self._sync()
        return batch_size * n / (time.perf_counter() - t0)

    def with_busy_core(self, batch_size: int, seconds: float, duty: float) -> float:
        """RoIs/s while another process keeps a second core busy `duty` of the time (pure Python, no GIL
        shared): how much the work the service does beside the engine costs the engine on this machine."""
        spin = ("import sys, time\nd = float(sys.argv[1])\nwhile True:\n    t = time.perf_counter()\n"
                "    while time.perf_counter() - t < 0.001 * d: pass\n    time.sleep(0.001 * (1 - d))\n")
        proc = subprocess.Popen([sys.executable, "-c", spin, str(duty)])
        try:
            time.sleep(0.2)
            return self.rois_per_s(batch_size, seconds)
        finally:
            proc.kill()
            proc.wait()

    def sweep(self, sizes: list[int], seconds: float) -> dict[str, Any]:
        out: dict[str, Any] = {"rois_per_s": {}, "prepare_ms_per_roi": self.prepare_ms_per_roi,
                               "precision": self.est.model_info["precision"],
                               "torch_threads": self.torch.get_num_threads()}
        for b in sizes:
            out["rois_per_s"][b] = self.rois_per_s(b, seconds)
            print(f"  engine only, batch {b:>3}: {out['rois_per_s'][b]:8.1f} RoIs/s", flush=True)
        if self.est.device.type == "cpu" and len(os.sched_getaffinity(0)) > 1:
            b = max(sizes)
            out["busy_core_probe"] = {"quiet": self.rois_per_s(b, seconds)}
            for duty in (0.15, 0.3):
                out["busy_core_probe"][duty] = self.with_busy_core(b, seconds, duty)
            print(f"  engine only, batch {b}, another core busy 0 / 15 / 30 % of the time: "
                  + " / ".join(f"{v:.1f}" for v in out["busy_core_probe"].values()) + " RoIs/s", flush=True)
        return out


# -- load levels --------------------------------------------------------------------------------


def metric_sums(text: str) -> dict[str, float]:
    """The _sum and _count samples of the service's histograms and its counters, summed over labels."""
    out: dict[str, float] = {}
    for line in text.splitlines():
        if line.startswith("#") or not line.startswith("pvit6d_"):
            continue
        name_labels, _, value = line.rpartition(" ")
        name = name_labels.split("{", 1)[0]
        if name.endswith(("_sum", "_count", "_total")):
            key = name
            if name.startswith("pvit6d_stage_duration_seconds"):
                stage = re.search(r'stage="([a-z]+)"', name_labels)
                key = f"{name}:{stage.group(1) if stage else ''}"
            out[key] = out.get(key, 0.0) + float(value)
    return out


def run_level(target: Any, payloads: list[Payload], mode: str, value: float, seconds: float,
              warmup_s: float) -> tuple[dict[str, Any], list[Outcome]]:
    async def go() -> tuple[list[Outcome], float]:
        t0 = time.monotonic()
        try:
            if mode == "closed":
                out = await closed_loop(target, payloads, int(value), seconds + warmup_s)
            else:
                mean = sum(p.rois for p in payloads) / len(payloads)
                out = await open_loop(target, payloads, value / mean, seconds + warmup_s, max_outstanding=256,
                                      seed=int(value * 10))
        finally:
            await target.close()
        return out, t0

    outcomes, t0 = asyncio.run(go())
    summary = summarize(outcomes, t0 + warmup_s, t0 + warmup_s + seconds).as_dict()
    summary["concurrency" if mode == "closed" else "offered_rois_per_s"] = value
    return summary, outcomes


def measure(name: str, make_target: Any, server: servers.Server | None, payloads: list[Payload], mode: str,
            levels: list[float], args: argparse.Namespace) -> tuple[list[dict[str, Any]], dict[float, list[Outcome]]]:
    rows, kept = [], {}
    for value in levels:
        before = metric_sums(server.metrics()) if server is not None and name != "litserve" else None
        cpu0, wall0 = server.cpu_seconds() if server is not None else 0.0, time.monotonic()
        row, outcomes = run_level(make_target(), payloads, mode, value, args.level_s, args.warmup_s)
        wall = time.monotonic() - wall0  # the level, its warm-up and the answers still in flight at its end
        if server is not None:
            row["server_cpu_cores"] = (server.cpu_seconds() - cpu0) / wall
        if before is not None:
            after = metric_sums(server.metrics())
            d = {k: after.get(k, 0.0) - before.get(k, 0.0) for k in after}
            batches = d.get("pvit6d_batch_size_rois_count", 0.0)
            row["mean_batch_rois"] = d.get("pvit6d_batch_size_rois_sum", 0.0) / batches if batches else 0.0
            row["engine_busy"] = d.get("pvit6d_batch_duration_seconds_sum", 0.0) / wall
            rois = d.get("pvit6d_engine_rois_total", 0.0)
            row["engine_ms_per_roi"] = 1000 * d.get("pvit6d_batch_duration_seconds_sum", 0.0) / rois if rois else 0.0
            n = d.get("pvit6d_stage_duration_seconds_count:decode", 0.0)
            row["stage_ms"] = {s: 1000 * d.get(f"pvit6d_stage_duration_seconds_sum:{s}", 0.0) / n if n else 0.0
                               for s in ("decode", "preprocess", "queue", "inference", "postprocess")}
        row["target"] = name
        rows.append(row)
        kept[value] = outcomes
        label = f"c={value:g}" if mode == "closed" else f"{value:7.1f} RoIs/s offered"
        extra = f" batch {row['mean_batch_rois']:.1f}, engine busy {row['engine_busy']:.2f}" if before else ""
        print(f"  {name:>12} {mode:>6} {label:>22}: {row['rois_per_s']:7.1f} RoIs/s, p50 {row['p50_ms']:7.1f} "
              f"p99 {row['p99_ms']:7.1f} ms, {row['statuses']}{extra}", flush=True)
    return rows, kept


def cdf_points(outcomes: list[Outcome]) -> list[float]:
    return sorted(o.latency_s * 1000 for o in outcomes if o.status == OK)


# -- the run ------------------------------------------------------------------------------------


def run(args: argparse.Namespace) -> dict[str, Any]:
    started = datetime.datetime.now(datetime.timezone.utc)
    load_start = os.getloadavg()
    workdir = Path(tempfile.mkdtemp(prefix="pvit6d-bench-"))
    checkpoint, model_desc = resolve_checkpoint(args, workdir)
    from pvit6d.models.checkpoint import read_sidecar

    _, sidecar = read_sidecar(checkpoint)
    obj_ids = [int(o["id"]) for o in sidecar["objects"]]
    payloads = make_payloads(obj_ids, n=96, seed=1, width=640, height=480, max_rois=8)
    mean_rois = sum(p.rois for p in payloads) / len(payloads)
    result: dict[str, Any] = {
        "started": started.isoformat(timespec="seconds"), "machine": machine_info(args.device),
        "load_avg_start": load_start, "model": model_desc, "model_config": sidecar["model"],
        "settings": {"max_batch_rois": args.max_batch_rois, "max_wait_ms": args.max_wait_ms,
                     "max_queue_rois": args.max_queue_rois, "torch_threads": args.torch_threads,
                     "preprocess_workers": args.preprocess_workers, "precision": args.precision},
        "requests": {"image": "640x480 JPEG", "mean_image_kib": sum(len(p.grpc_body) for p in payloads)
                     / len(payloads) / 1024, "detections": "1-8 (uniform)", "mean_rois": mean_rois},
        "level_s": args.level_s, "warmup_s": args.warmup_s,
    }
    print(f"model: {model_desc}; device {args.device}; load average {load_start[0]:.2f}", flush=True)

    print("engine only:", flush=True)
    engine = EngineOnly(checkpoint, args, payloads)
    result["engine"] = engine.sweep(sorted({1, 8, args.max_batch_rois}), args.engine_s)

    settings = {"device": args.device, "precision": args.precision, "torch_threads": args.torch_threads,
                "max_batch_rois": args.max_batch_rois, "max_wait_ms": args.max_wait_ms,
                "max_queue_rois": args.max_queue_rois, "max_detections": 8,
                "preprocess_workers": args.preprocess_workers,
                "warmup_batch_sizes": ",".join(str(b) for b in sorted({1, 8, args.max_batch_rois}))}
    svc = servers.service(checkpoint, workdir / "service.log", settings)
    peer = None if args.no_litserve else servers.litserve(
        checkpoint, workdir / "litserve.log", args.device, args.precision, args.torch_threads, args.max_batch_rois,
        args.max_wait_ms)
    kept: dict[str, dict[float, list[Outcome]]] = {}
    freeze_gc()
    try:
        svc.start()
        if peer is not None:
            peer.start()
        targets = {"service_rest": (lambda: HttpTarget("127.0.0.1", svc.http_port), svc),
                   "service_grpc": (lambda: GrpcTarget(f"127.0.0.1:{svc.grpc_port}"), svc)}
        if peer is not None:
            targets["litserve"] = (lambda: HttpTarget("127.0.0.1", peer.http_port, path="/predict"), peer)
        closed = {}
        print("closed loop:", flush=True)
        for name, (make, server) in targets.items():
            rows, _ = measure(name, make, server, payloads, "closed", args.concurrency, args)
            closed[name] = rows
        result["closed"] = closed
        saturating = {k: max(rows, key=lambda r: r["rois_per_s"])["concurrency"] for k, rows in closed.items()}
        sweep_capacity = {k: max(r["rois_per_s"] for r in rows) for k, rows in closed.items()}
        failed = [k for k, v in sweep_capacity.items() if v <= 0]
        if failed:
            logs = {"litserve": peer.log() if peer else "", "service_rest": svc.log(), "service_grpc": svc.log()}
            raise RuntimeError(f"{failed} answered no request successfully; its log:\n{logs[failed[0]][-3000:]}")
        base = min(sweep_capacity["service_rest"], sweep_capacity.get("litserve", sweep_capacity["service_rest"]))
        seventy = round(0.7 * base, 1)
        offered = sorted({round(f * base, 1) for f in args.open_fractions} | {seventy,
                                                                              round(1.5 * base, 1)})
        result["open_base_rois_per_s"] = base
        result["seventy_rois_per_s"] = seventy
        print(f"open loop (fractions of {base:.1f} RoIs/s):", flush=True)
        result["open"] = {}
        for name, (make, server) in targets.items():
            rows, kept[name] = measure(name, make, server, payloads, "open", offered, args)
            result["open"][name] = rows
        # paired rounds: the engine alone, every target at its saturating level and the 70 % point of service
        # REST and LitServe, back to back, so that each ratio compares figures taken under the same load
        paired: dict[str, list[float]] = {k: [] for k in ("engine", *targets)}
        p99: dict[str, list[float]] = {k: [next(r["p99_ms"] for r in result["open"][k]
                                                 if r["offered_rois_per_s"] == seventy)]
                                       for k in targets if k in ("service_rest", "litserve")}
        for i in range(args.rounds):
            print(f"paired round {i + 1} of {args.rounds}:", flush=True)
            paired["engine"].append(engine.rois_per_s(args.max_batch_rois, args.engine_s))
            print(f"  engine only, batch {args.max_batch_rois}: {paired['engine'][-1]:8.1f} RoIs/s", flush=True)
            for name, (make, server) in targets.items():
                rows, _ = measure(name, make, server, payloads, "closed", [saturating[name]], args)
                paired[name].append(rows[0]["rois_per_s"])
            for name in p99:
                make, server = targets[name]
                rows, _ = measure(name, make, server, payloads, "open", [seventy], args)
                p99[name].append(rows[0]["p99_ms"])
        result["paired_rounds"] = paired
        result["p99_rounds_at_70pct_ms"] = p99
        capacity = {k: max([sweep_capacity[k], *paired[k]]) for k in targets}
        result["capacity"] = capacity
        result["ceiling_rois_per_s"] = max([result["engine"]["rois_per_s"][args.max_batch_rois], *paired["engine"]])
    finally:
        svc.stop()
        if peer is not None:
            peer.stop()

    print("batching off (max_batch_rois=1):", flush=True)
    off = servers.service(checkpoint, workdir / "service-off.log",
                          {**settings, "max_batch_rois": 1, "max_wait_ms": 0, "warmup_batch_sizes": "1"})
    try:
        off.start()
        result["batching_off"] = {}
        for name, make in (("service_rest", lambda: HttpTarget("127.0.0.1", off.http_port)),
                           ("service_grpc", lambda: GrpcTarget(f"127.0.0.1:{off.grpc_port}"))):
            rows, _ = measure(name, make, off, payloads, "closed", [saturating[name]], args)
            result["batching_off"][name] = rows[0]
    finally:
        off.stop()

    ratios: dict[str, Any] = {}
    for proto in ("service_rest", "service_grpc"):
        ratios[f"{proto}_vs_engine"] = median([a / b for a, b in zip(paired[proto], paired["engine"], strict=True)])
        ratios[f"{proto}_batching_on_vs_off"] = median(paired[proto]) / result["batching_off"][proto]["rois_per_s"]
        if "litserve" in targets:
            ratios[f"{proto}_vs_litserve"] = median([a / b for a, b in zip(paired[proto], paired["litserve"],
                                                                           strict=True)])
    if "litserve" in p99:
        ratios["p99_at_70pct_ms"] = {k: median(v) for k, v in p99.items()}
        ratios["p99_service_rest_over_litserve"] = median([a / b for a, b in zip(p99["service_rest"], p99["litserve"],
                                                                                 strict=True)])  # incl. the sweep
        result["cdf_at_70pct_ms"] = {k: cdf_points(kept[k][seventy]) for k in kept}
    result["ratios"] = ratios
    result["targets_met"] = targets_met(ratios)
    result["load_avg_end"] = os.getloadavg()
    result["seconds"] = (datetime.datetime.now(datetime.timezone.utc) - started).total_seconds()
    return result


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--checkpoint", type=Path, default=None, help="default: the bundled model, else a random one")
    p.add_argument("--random-variant", default="xs@128", help="VARIANT[@INPUT] of the random model (no checkpoint)")
    p.add_argument("--device", default="auto", help="auto (CUDA if present), cpu, cuda")
    p.add_argument("--precision", default="auto", help="auto (the service's default), fp32, bf16")
    p.add_argument("--torch-threads", type=int, default=None,
                   help="torch threads of engine, service and LitServe alike (default: cores - 1 on the CPU, "
                        "leaving a core to transports, decoding and the load generator; the service's own on CUDA)")
    p.add_argument("--preprocess-workers", type=int, default=2)
    p.add_argument("--max-batch-rois", type=int, default=32)
    p.add_argument("--max-wait-ms", type=float, default=5.0)
    p.add_argument("--max-queue-rois", type=int, default=160,
                   help="1 to 2 s of capacity on 2 CPU cores (xs: 1 s, lite0: 1.2-1.9 s)")
    p.add_argument("--concurrency", default="1,4,16,32", help="closed-loop levels")
    p.add_argument("--open-fractions", default="0.25,0.5,0.7,0.9,1.2", help="open-loop levels (x capacity)")
    p.add_argument("--level-s", type=float, default=6.0, help="measured seconds per load level")
    p.add_argument("--warmup-s", type=float, default=1.5, help="unmeasured seconds before each level")
    p.add_argument("--engine-s", type=float, default=3.0, help="seconds per engine-only batch size")
    p.add_argument("--rounds", type=int, default=3,
                   help="paired rounds (engine only, every target at saturation, the 70 %% points back to back); "
                        "ratios are the medians of the per-round ratios")
    p.add_argument("--no-litserve", action="store_true")
    p.add_argument("--quick", action="store_true", help="tiny random model, two levels each, ~1 min")
    p.add_argument("--json", type=Path, default=None, help="write every figure here")
    p.add_argument("--from-json", type=Path, default=None, help="no run: rewrite --write-md from this --json file")
    p.add_argument("--write-md", type=Path, default=None, help="replace the service sections of this Markdown file")
    p.add_argument("--plots-dir", type=Path, default=REPO / "bench" / "plots")
    args = p.parse_args(argv)
    if args.quick:
        args.random_variant = "xxs@64" if args.checkpoint is None else args.random_variant
        args.concurrency, args.open_fractions = "2,8", "0.7,1.2"
        args.level_s, args.warmup_s, args.engine_s, args.rounds = 1.5, 0.5, 0.5, 1
        args.max_batch_rois = min(args.max_batch_rois, 16)
    if args.device == "auto":
        import torch

        args.device = "cuda" if torch.cuda.is_available() else "cpu"
    if args.torch_threads is None:
        args.torch_threads = max(1, len(os.sched_getaffinity(0)) - 1) if args.device == "cpu" else 0
    args.concurrency = [float(c) for c in args.concurrency.split(",")]
    args.open_fractions = [float(f) for f in args.open_fractions.split(",")]
    return args


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    if args.from_json is not None:  # only rewrite the Markdown (and plots) of an earlier run
        result = json.loads(args.from_json.read_text())
    else:
        result = run(args)
    print_ratios(result)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(result, default=str) + "\n")
        print(f"wrote {args.json}")
    if args.write_md:
        plots = plot(result, args.plots_dir)
        write_md(args.write_md, markdown(result, plots, args.write_md.resolve().parent))
        print(f"wrote {args.write_md} and {', '.join(str(p) for p in plots)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
