"""Fixtures of the deployment tests: the repository's paths, small real checkpoints, one server.

The checkpoints are for the two synthetic objects of tests/data/synthetic_bop.py, random seeded
weights, saved with save_checkpoint, so the server loads them as it loads a trained one (the bundled
default model is not needed for these tests): PViT-6D's smallest variant ("xxs", 64 px, no SCCA) for
the shared server, and the hybrid "lite0" (timm's EfficientNet-Lite0 stem, SCCA attn-q as the default
model's config, 64 px) for the install test, so that the installed service builds the stem with timm.
"""

from __future__ import annotations

import socket
from collections.abc import Iterator
from pathlib import Path

import pytest
import torch

from pvit6d.models.checkpoint import save_checkpoint
from pvit6d.models.pvit6d import create_model
from pvit6d.objects import ObjectRegistry
from service.settings import ServiceSettings
from tests.data.synthetic_bop import write_models
from tests.service.server_thread import ServerThread

REPO = Path(__file__).resolve().parents[2]
DEPLOY = REPO / "deploy"
DETECTIONS = [{"obj_id": 1, "bbox": [40.0, 50.0, 60.0, 40.0], "score": 0.9},
              {"obj_id": 2, "bbox": [150.0, 100.0, 50.0, 55.0], "score": 0.8}]


def free_port() -> int:
    """A TCP port free on 127.0.0.1 now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _checkpoint(root: Path, variant: str, **overrides: object) -> Path:
    write_models(root / "models")
    registry = ObjectRegistry.from_models_dir(root / "models", load_meshes=False)
    torch.manual_seed(0)
    model = create_model(variant, num_objects=len(registry), input_size=64, **overrides)
    return save_checkpoint(root / "checkpoint", model, registry.to_metadata())


@pytest.fixture(scope="session")
def deploy_checkpoint(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return _checkpoint(tmp_path_factory.mktemp("deploy-model"), "xxs", scca="none")


@pytest.fixture(scope="session")
def deploy_hybrid_checkpoint(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """lite0 (2.5 M parameters, 10 MB): serving it builds timm's EfficientNet-Lite0 stages."""
    return _checkpoint(tmp_path_factory.mktemp("deploy-hybrid-model"), "lite0", scca="attn-q")


@pytest.fixture(scope="session")
def deploy_server(deploy_checkpoint: Path) -> Iterator[ServerThread]:
    """One server on free 127.0.0.1 ports (fp32, CPU), shared by the deployment tests."""
    settings = ServiceSettings(checkpoint=deploy_checkpoint, host="127.0.0.1", http_port=0, grpc_port=0,
                               device="cpu", precision="fp32", warmup_batch_sizes=(1,), max_batch_rois=8,
                               max_wait_ms=5.0, preprocess_workers=1, torch_threads=1, log_level="warning")
    server = ServerThread(settings).start()
    yield server
    server.stop()
