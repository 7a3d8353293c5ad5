"""`pvit6d serve`: start the REST + gRPC service (service/).

Flags override the PVIT6D_* environment (see service/settings.py for every setting); with no
checkpoint it serves the bundled default model.
"""

from __future__ import annotations

import argparse

SERVE_FLAGS = {  # flag -> (settings field, type, help)
    "--checkpoint": ("checkpoint", str, "checkpoint folder (default: PVIT6D_CHECKPOINT or the bundled model)"),
    "--host": ("host", str, "address to bind (default 0.0.0.0)"),
    "--http-port": ("http_port", int, "REST port (default 8000)"),
    "--grpc-port": ("grpc_port", int, "gRPC port (default 50051)"),
    "--device": ("device", str, "auto | cpu | cuda | cuda:N"),
    "--precision": ("precision", str, "auto | fp32 | bf16"),
    "--max-batch-rois": ("max_batch_rois", int, "most crops per forward pass (V per RoI at V views; default 32)"),
    "--max-wait-ms": ("max_wait_ms", float, "batching wait of the oldest RoI (default 5)"),
    "--max-queue-rois": ("max_queue_rois", int, "queue bound in crops (detections x views; default 256)"),
    "--min-confidence": ("min_confidence", str, "default threshold: a number in [0, 1], 'calibrated' (the "
                         "model's per-object thresholds) or 'auto' (default: calibrated if the model has "
                         "them, else 0)"),
    "--min-precision": ("min_precision", float, "which stored calibration applies by default (default: the highest)"),
    "--box-fit": ("box_fit", str, "true | false: fit each translation to its detection box (default true)"),
    "--views": ("views", int, "1 | 3 | 5 | 9: test-time crop views per detection (default 1)"),
    "--log-level": ("log_level", str, "debug | info | warning | error"),
}


def add_serve_arguments(parser: argparse.ArgumentParser) -> None:
    for flag, (_, kind, text) in SERVE_FLAGS.items():
        parser.add_argument(flag, type=kind, default=None, help=text)


def run_serve(args: argparse.Namespace) -> int:
    # Joining the library to the service is the composition root's job (the CLI, this package):
    # the library never imports service/, and this import runs only when `pvit6d serve` does.
    from service.__main__ import main

    overrides = {field: getattr(args, flag[2:].replace("-", "_")) for flag, (field, _, _) in SERVE_FLAGS.items()}
    return main(**overrides)
