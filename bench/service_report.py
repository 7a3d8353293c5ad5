"""The service benchmark's report: its ratios against the targets, the console summary, the plots and the
BENCHMARKS.md section (between BEGIN and END), all from the result dict of `bench/service.py`'s run."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from bench.load_generator import OK
from bench.md_section import replace_section

BEGIN, END = "<!-- service-bench:begin -->", "<!-- service-bench:end -->"
TARGETS = {"service_vs_engine": 0.9, "service_vs_litserve": 1.0}  # RoIs/s ratios the service must reach
# the names of the targets in targets_met (and the result JSON); the Markdown table looks them up
REST_VS_ENGINE = f"service >= {TARGETS['service_vs_engine']}x engine only (REST)"
GRPC_VS_ENGINE = f"service >= {TARGETS['service_vs_engine']}x engine only (gRPC)"
REST_VS_LITSERVE = f"service >= {TARGETS['service_vs_litserve']}x LitServe RoIs/s (REST)"
P99_VS_LITSERVE = "service p99 <= LitServe p99 at 70 % of capacity (REST)"
BATCHING_REST, BATCHING_GRPC = "batching raises RoIs/s (REST)", "batching raises RoIs/s (gRPC)"


def median(values: list[float]) -> float:
    s = sorted(values)
    n = len(s)
    return s[n // 2] if n % 2 else (s[n // 2 - 1] + s[n // 2]) / 2


def targets_met(r: dict[str, Any]) -> dict[str, bool]:
    """Each target of the issue, met or not, from the ratios of one run."""
    engine, peer = TARGETS["service_vs_engine"], TARGETS["service_vs_litserve"]
    met = {REST_VS_ENGINE: r["service_rest_vs_engine"] >= engine,
           GRPC_VS_ENGINE: r["service_grpc_vs_engine"] >= engine,
           BATCHING_REST: r["service_rest_batching_on_vs_off"] > 1.0,
           BATCHING_GRPC: r["service_grpc_batching_on_vs_off"] > 1.0}
    if "service_rest_vs_litserve" in r:
        met[REST_VS_LITSERVE] = r["service_rest_vs_litserve"] >= peer
    if "p99_service_rest_over_litserve" in r:
        met[P99_VS_LITSERVE] = r["p99_service_rest_over_litserve"] <= 1.0
    return met


# -- report -------------------------------------------------------------------------------------


def print_ratios(result: dict[str, Any]) -> None:
    r = result["ratios"]
    print("\nratios (same run, same load generator, same requests):")
    for k, v in r.items():
        if isinstance(v, dict):
            print(f"  {k}: " + ", ".join(f"{n} {x:.1f}" for n, x in v.items()))
        else:
            print(f"  {k}: {v:.2f}")
    for k, ok in result["targets_met"].items():
        print(f"  [{'met' if ok else 'MISSED'}] {k}")
    print(f"load average: start {result['load_avg_start'][0]:.2f}, end {result['load_avg_end'][0]:.2f}; "
          f"{result['seconds']:.0f} s")


def plot(result: dict[str, Any], plots_dir: Path) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    plots_dir.mkdir(parents=True, exist_ok=True)
    labels = {"service_rest": "service REST", "service_grpc": "service gRPC", "litserve": "LitServe (REST)"}
    fig, ax = plt.subplots(figsize=(6, 4))
    for name, rows in result["open"].items():
        ax.plot([r["offered_rois_per_s"] for r in rows], [r["rois_per_s"] for r in rows], "o-", label=labels[name])
    ceiling = result["ceiling_rois_per_s"]
    ax.axhline(ceiling, color="grey", ls="--", label="engine only (ceiling)")
    for name, row in result.get("batching_off", {}).items():
        ax.axhline(row["rois_per_s"], ls=":", color="C0" if name == "service_rest" else "C1",
                   label=f"{labels[name]}, batching off")
    ax.set_xlabel("offered load (RoIs/s, open loop)")
    ax.set_ylabel("answered RoIs/s")
    ax.set_title("Throughput against offered load")
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    paths = [plots_dir / "service_throughput.png"]
    fig.savefig(paths[0], dpi=80)
    plt.close(fig)
    if not result.get("cdf_at_70pct_ms"):
        old = plots_dir / "service_latency_cdf.png"
        return paths + ([old] if old.is_file() else [])
    fig, ax = plt.subplots(figsize=(6, 4))
    for name, lat in result["cdf_at_70pct_ms"].items():
        if lat:
            ax.plot(lat, [(i + 1) / len(lat) for i in range(len(lat))], label=labels[name])
    ax.set_xscale("log")
    ax.set_xlabel("latency (ms, end to end at the client)")
    ax.set_ylabel("fraction of requests")
    ax.set_title(f"Latency CDF at {result['seventy_rois_per_s']:.0f} RoIs/s offered (70 % of capacity)")
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3, which="both")
    fig.tight_layout()
    paths.append(plots_dir / "service_latency_cdf.png")
    fig.savefig(paths[1], dpi=80)
    plt.close(fig)
    return paths


def markdown(result: dict[str, Any], plots: list[Path], md_dir: Path) -> str:
    m, s, r = result["machine"], result["settings"], result["ratios"]
    cfg = result["model_config"]
    eng = result["engine"]
    lines = [
        "## Service benchmark (`bench/service.py`)",
        "",
        f"Regenerate with `python bench/service.py --write-md BENCHMARKS.md` ({result['seconds'] / 60:.0f} min here). "
        f"Run of {result['started']} on {m['cores']} cores ({m['cpu']}"
        + (f", {m['gpu']}" if "gpu" in m else "") + f"), device {m['device']}, torch {m['torch']}; "
        f"load average {result['load_avg_start'][0]:.2f} at the start and {result['load_avg_end'][0]:.2f} at the "
        "end" + (" (other jobs were running: figures are noisy; rerun on a quiet machine for final figures)."
                 if result["load_avg_start"][0] > 1.5 else " (the benchmark's own processes; no other jobs)."),
        "",
        f"Model: {result['model']}: variant {cfg['variant']}, input {cfg['input_size']} px, SCCA {cfg['scca']}, "
        f"{eng['precision']}, {eng['torch_threads']} torch thread(s). Service settings: max_batch_rois "
        f"{s['max_batch_rois']}, max_wait_ms {s['max_wait_ms']:g}, max_queue_rois {s['max_queue_rois']}, "
        f"{s['preprocess_workers']} preprocessing threads. Requests: {result['requests']['image']} "
        f"(~{result['requests']['mean_image_kib']:.0f} KiB), {result['requests']['detections']} detections "
        f"(mean {result['requests']['mean_rois']:.2f} RoIs); every load level runs {result['level_s']:g} s after "
        f"{result['warmup_s']:g} s of warm-up. The load generator (bench/load_generator.py) runs on the same machine.",
        "",
        "**LitServe, configured to the same limits.** LitServe batches requests, the service batches RoIs. Each "
        "LitServe request is one image with its detections; LitServe's `max_batch_size` is max_batch_rois "
        "(requests) and its `batch_timeout` max_wait; its batch is the concatenation of those requests' RoIs, run "
        "in forward passes of at most max_batch_rois RoIs, the same device batch limit as the service "
        "(bench/litserve_peer.py). Decoding and cropping run in LitServe's worker, as its `decode_request` intends.",
        "",
        "### Ratios and targets",
        "",
        "| ratio | value | target | met |",
        "|---|---|---|---|",
    ]
    met = result["targets_met"]
    engine, peer = TARGETS["service_vs_engine"], TARGETS["service_vs_litserve"]

    def row(label: str, value: str, target: str, key: str) -> None:
        lines.append(f"| {label} | {value} | {target} | {'yes' if met.get(key) else '**no**'} |")

    row(f"service REST at saturation / engine only at batch {s['max_batch_rois']} (median of paired rounds)",
        f"{r['service_rest_vs_engine']:.2f}", f">= {engine}", REST_VS_ENGINE)
    row("service gRPC at saturation / engine only", f"{r['service_grpc_vs_engine']:.2f}", f">= {engine}",
        GRPC_VS_ENGINE)
    if "service_rest_vs_litserve" in r:
        row("service REST / LitServe, RoIs/s at saturation", f"{r['service_rest_vs_litserve']:.2f}", f">= {peer}",
            REST_VS_LITSERVE)
    if "p99_service_rest_over_litserve" in r:
        p = r["p99_at_70pct_ms"]
        row(f"p99 at 70 % of capacity ({result['seventy_rois_per_s']:.0f} RoIs/s): service REST / LitServe, median "
            "of the per-round ratios",
            f"{r['p99_service_rest_over_litserve']:.2f} (medians of the p99s: {p['service_rest']:.0f} / "
            f"{p['litserve']:.0f} ms)",
            "<= 1.0", P99_VS_LITSERVE)
    row("batching on / off, REST", f"{r['service_rest_batching_on_vs_off']:.2f}", "> 1",
        BATCHING_REST)
    row("batching on / off, gRPC", f"{r['service_grpc_batching_on_vs_off']:.2f}", "> 1",
        BATCHING_GRPC)
    paired, p99r = result["paired_rounds"], result["p99_rounds_at_70pct_ms"]
    n = len(paired["engine"])
    lines += ["", f"### Paired rounds ({n})", "",
              f"Each round runs the engine alone at batch {s['max_batch_rois']}, then every target at its saturating "
              "concurrency, then service REST and LitServe at the 70 % point, back to back, so that each ratio "
              "compares figures taken under the same load on this shared machine; the ratios above are the medians "
              "of the per-round ratios (RoIs/s; p99 in ms).", "",
              "| | " + " | ".join(f"round {i + 1}" for i in range(n)) + " | median |", "|---|" + "---|" * (n + 1)]
    labels = {"engine": f"engine only, batch {s['max_batch_rois']}", "service_rest": "service REST",
              "service_grpc": "service gRPC", "litserve": "LitServe"}
    for k, v in paired.items():
        lines.append(f"| {labels[k]} RoIs/s | " + " | ".join(f"{x:.1f}" for x in v) + f" | {median(v):.1f} |")
    for proto in ("service_rest", "service_grpc"):
        rs = [a / b for a, b in zip(paired[proto], paired["engine"], strict=True)]
        lines.append(f"| {labels[proto]} / engine | " + " | ".join(f"{x:.2f}" for x in rs) + f" | {median(rs):.2f} |")
    for k, v in p99r.items():  # v[0] comes from the open-loop sweep; the median includes it
        lines.append(f"| {labels[k]} p99 ms at 70 % (median with the sweep's {v[0]:.0f}) | "
                     + " | ".join(f"{x:.0f}" for x in v[1:]) + f" | {median(v):.0f} |")
    lines += ["", "### Engine only (the ceiling)", "",
              "| batch (RoIs) | RoIs/s |", "|---|---|"]
    lines += [f"| {b} | {v:.1f} |" for b, v in eng["rois_per_s"].items()]
    lines += ["", f"prepare (JPEG decode + crops) outside the engine: {eng['prepare_ms_per_roi']:.2f} ms per RoI.",
              "", "### Closed loop (saturation)", "",
              "| target | concurrency | RoIs/s | requests/s | p50 ms | p95 ms | p99 ms | mean batch | engine busy "
              "| server CPU (cores) |",
              "|---|---|---|---|---|---|---|---|---|---|"]
    names = {"service_rest": "service REST", "service_grpc": "service gRPC", "litserve": "LitServe"}
    for name, rows in result["closed"].items():
        for x in rows:
            lines.append(f"| {names[name]} | {x['concurrency']:g} | {x['rois_per_s']:.1f} | {x['requests_per_s']:.1f} "
                         f"| {x['p50_ms']:.0f} | {x['p95_ms']:.0f} | {x['p99_ms']:.0f} | "
                         f"{x.get('mean_batch_rois', float('nan')):.1f} | {x.get('engine_busy', float('nan')):.2f} | "
                         f"{x.get('server_cpu_cores', float('nan')):.2f} |")
    lines += ["", f"### Open loop (Poisson arrivals; fractions of {result['open_base_rois_per_s']:.1f} RoIs/s, the "
              "lower capacity of service REST and LitServe, plus 1.5x the service's)", "",
              "| target | offered RoIs/s | answered RoIs/s | p50 ms | p95 ms | p99 ms | overloaded | other |",
              "|---|---|---|---|---|---|---|---|"]
    for name, rows in result["open"].items():
        for x in rows:
            st = x["statuses"]
            other = sum(v for k, v in st.items() if k not in (OK, "overloaded"))
            lines.append(f"| {names[name]} | {x['offered_rois_per_s']:.1f} | {x['rois_per_s']:.1f} | "
                         f"{x['p50_ms']:.0f} | {x['p95_ms']:.0f} | {x['p99_ms']:.0f} | {st.get('overloaded', 0)} | "
                         f"{other} |")
    off = result["batching_off"]
    lines += ["", "### Batching on and off (closed loop at the saturating concurrency)", "",
              "| transport | batching on RoIs/s | batching off RoIs/s | on / off |", "|---|---|---|---|"]
    for name in ("service_rest", "service_grpc"):
        on = median(result["paired_rounds"][name])
        lines.append(f"| {names[name]} | {on:.1f} (median of the paired rounds) | {off[name]['rois_per_s']:.1f} | "
                     f"{on / off[name]['rois_per_s']:.2f} |")
    sat = max(result["closed"]["service_rest"], key=lambda x: x["rois_per_s"])
    lines += ["", "### Where the time goes (service REST at saturation, from its own metrics)", "",
              "Mean per request: " + ", ".join(f"{k} {v:.1f} ms" for k, v in sat.get("stage_ms", {}).items())
              + f". Mean batch {sat.get('mean_batch_rois', 0):.1f} RoIs; the engine was busy "
              f"{100 * sat.get('engine_busy', 0):.0f} % of the time; the server process used "
              f"{sat.get('server_cpu_cores', 0):.2f} cores. Inside the service a forward pass took "
              f"{sat.get('engine_ms_per_roi', 0):.1f} ms per RoI, against "
              f"{1000 / median(result['paired_rounds']['engine']):.1f} ms for the engine alone at batch "
              f"{s['max_batch_rois']} (median of the paired rounds; "
              f"{1000 / result['ceiling_rois_per_s']:.1f} ms at its best): when the engine is busy all the time, the "
              "gap is the model running slower beside the work the service does on the same cores (HTTP/gRPC, "
              f"JSON, JPEG decoding and cropping: {eng['prepare_ms_per_roi']:.2f} ms per RoI for decoding and "
              "cropping alone) and beside the load generator."]
    probe = eng.get("busy_core_probe")
    if probe:
        q = probe["quiet"]
        lines += ["", "CPU interference probe (engine alone at batch "
                  f"{s['max_batch_rois']}, while another process keeps a second core busy part of the time, no GIL "
                  "shared): " + ", ".join(f"{'idle' if k == 'quiet' else f'{float(k) * 100:.0f} % busy'}: "
                                          f"{v:.1f} RoIs/s ({v / q:.2f}x)" for k, v in probe.items())
                  + ". " + interference_verdict(probe)]
    for p in plots:
        lines += ["", f"![{p.stem}]({os.path.relpath(p, md_dir)})"]
    return "\n".join(lines) + "\n"


def interference_verdict(probe: dict[str, float]) -> str:
    """What the busy-core probe of this run shows (a slowdown beyond 10 % or not)."""
    worst = min(v for k, v in probe.items() if k != "quiet") / probe["quiet"]
    if worst < 0.9:
        return ("In this run work on one core slowed the model on the other: whatever the service runs beside "
                "the engine (transports, decoding, cropping) costs engine throughput, even without sharing the GIL.")
    return (f"In this run the probe showed no slowdown beyond 10 % (worst {worst:.2f}x; the idle figure itself "
            "varies by that much from run to run), so it does not explain the gap to the engine alone here.")


def write_md(path: Path, section: str) -> None:
    """Replace the service section between its markers."""
    replace_section(path, BEGIN, END, section)
