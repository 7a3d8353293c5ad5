"""Fixtures of the reliability suite (tests/reliability, marker `reliability`).

PVIT6D_RELIABILITY_QUICK=1 shortens the long checks for local iteration (the overload runs 10 s
instead of 60 s, fewer fuzzing examples); CI runs the full sizes. Every test records its figure in
the `figures` store, written at the end of the session (see figures.py).
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path

import pytest

from tests.reliability.figures import DEFAULT_PATH, FigureStore
from tests.reliability.service_process import ServiceProcess
from tests.service.conftest import BODY_LIMIT, checkpoint_dir, models_dir  # noqa: F401  (shared fixtures)

QUICK = os.environ.get("PVIT6D_RELIABILITY_QUICK", "") not in ("", "0")


def sized(full: float, quick: float) -> float:
    """The full-size value in CI, the quick one with PVIT6D_RELIABILITY_QUICK=1."""
    return quick if QUICK else full


@pytest.fixture(scope="session")
def figures() -> Iterator[FigureStore]:
    store = FigureStore(Path(os.environ.get("PVIT6D_RELIABILITY_FIGURES", DEFAULT_PATH)), QUICK)
    yield store
    store.write()


@pytest.fixture(scope="session")
def real_server(checkpoint_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> Iterator[ServiceProcess]:  # noqa: F811
    """`python -m service` in its own process on the small real checkpoint, with the limits of
    tests/service/conftest.py (2 MiB bodies, 16 detections, 64 queued RoIs)."""
    proc = ServiceProcess(tmp_path_factory.mktemp("real-server") / "server.log", real_server_env(checkpoint_dir))
    proc.start()
    yield proc
    proc.stop()


def real_server_env(checkpoint: Path, **overrides: object) -> dict[str, object]:
    """PVIT6D_* settings of the real-model servers; overrides by setting name (max_image_pixels=...)."""
    env: dict[str, object] = {
        "PVIT6D_CHECKPOINT": checkpoint, "PVIT6D_MAX_BATCH_ROIS": 16, "PVIT6D_MAX_WAIT_MS": 2,
        "PVIT6D_WARMUP_BATCH_SIZES": "1,4", "PVIT6D_MAX_BODY_BYTES": BODY_LIMIT,
        "PVIT6D_GRPC_MAX_MESSAGE_BYTES": BODY_LIMIT, "PVIT6D_MAX_DETECTIONS": 16, "PVIT6D_MAX_QUEUE_ROIS": 64,
        "PVIT6D_PREPROCESS_WORKERS": 2,
    }
    env.update({f"PVIT6D_{k.upper()}": v for k, v in overrides.items()})
    return env
