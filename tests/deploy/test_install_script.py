"""The image's recipe without an image: the Dockerfile's RUN lines (deploy/install.sh), run as they
are in a fresh virtual environment on a copy of the build context (.dockerignore applied), install
exactly the pinned set; the installed service (not the source tree) then starts with the runtime
stage's environment, becomes ready, answers a pose request over REST and gRPC, passes the image's
HEALTHCHECK command, and stops on SIGTERM with exit code 0.

Differences from `docker build`, on purpose: torch and torchvision come from pip's configured index
(`--torch-index pip-config`; on the test machines the local disk) instead of PyTorch's CPU index or
PyPI, the venv lives in a temporary folder instead of /opt/venv, and the model is a small test
checkpoint of the hybrid variant lite0, so the installed service builds timm's EfficientNet-Lite0
stem (timm imports torchvision, which must fit the installed torch). The variant is cuda: the only
torch 2.14.1 on the test machines' disk is the CUDA build (x86_64), which does not import without
its CUDA libraries, so the test installs deploy/requirements.lock plus deploy/requirements-cuda.lock,
about 5.5 GB, and runs the service on the CPU. The CPU variant differs only in torch's and
torchvision's builds (PyTorch's CPU index, not reachable from the test machines) and in leaving the
CUDA lock out; test_requirements_lock.py checks that lock holds only CUDA libraries.
"""

from __future__ import annotations

import json
import os
import shlex
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest

from pvit6d.client import GrpcPoseClient
from tests.deploy import dockerfile, dockerignore, lockfile
from tests.deploy.conftest import DEPLOY, DETECTIONS, REPO, free_port
from tests.service import images

BUNDLED_MODEL = REPO / "pvit6d" / "weights" / "default" / "model.json"
VARIANT = "cuda"  # see the module docstring
INSTALL_TIMEOUT_S = 420  # per install step
# The whole test, over pytest's 600 s: the venv is 5.5 GB (torch 2.14.1's CUDA build and its CUDA
# libraries) instead of 1.4 GB (torch 2.13.0's CPU build), and removing it afterwards takes as long as
# a good part of the install. On 2026-12-19, on the project's 2-core machine with training runs beside
# it, `pytest -s --durations=5 tests/deploy/test_install_script.py` took 253 s, 324 s and 289 s (the
# last two: deps step 159 and 151 s, app step 32 and 25 s, removal 99 and 83 s); the deps step of 61088a4
# (torch 2.13.0), `sh deploy/install.sh --stage deps --torch-index pip-config VENV`, took 117 s.
TEST_TIMEOUT_S = 900


def builder_runs() -> list[list[str]]:
    """argv of each RUN line of the builder stage, ${VARIANT} and ${TORCH_INDEX} filled in."""
    _, stages = dockerfile.stages(REPO / "Dockerfile")
    builder = next(s for s in stages if s.name == "builder")
    out = []
    for run in builder.all("RUN"):
        text = run.args.replace("${VARIANT}", VARIANT).replace("${TORCH_INDEX}", "pip-config")
        out.append(shlex.split(text))
    return out


def runtime_env(venv: Path, tmp: Path) -> dict[str, str]:
    """The runtime stage's ENV, its paths moved into the test folders, over this environment less
    anything that would let the source tree or the test venv leak in."""
    _, stages = dockerfile.stages(REPO / "Dockerfile")
    image_env: dict[str, str] = {}
    for ins in stages[-1].all("ENV"):
        image_env.update(ins.key_values())
    env = {k: v for k, v in os.environ.items()
           if not k.startswith("PVIT6D_") and k not in ("PYTHONPATH", "PYTHONHOME", "VIRTUAL_ENV")}
    for name, value in image_env.items():
        value = value.replace("${PATH}", env.get("PATH", "/usr/bin:/bin")).replace("/opt/venv", str(venv))
        env[name] = value.replace("/tmp", str(tmp)) if name in ("HOME", "TMPDIR") else value
    return env


def run(argv: list[str], cwd: Path, env: dict[str, str], timeout: float) -> subprocess.CompletedProcess[str]:
    return subprocess.run(argv, cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout)


@pytest.mark.slow
@pytest.mark.timeout(TEST_TIMEOUT_S)
def test_the_dockerfile_install_steps_make_a_working_service(tmp_path, deploy_hybrid_checkpoint):
    venv = tmp_path / "venv"
    try:
        check_the_install(tmp_path, venv, deploy_hybrid_checkpoint)
    finally:
        removing = time.monotonic()
        shutil.rmtree(venv, ignore_errors=True)  # 5.5 GB; pytest keeps the last runs' tmp_path folders
        print(f"venv removed in {time.monotonic() - removing:.0f} s")


def pinned_set() -> dict[str, str]:
    """What the install of VARIANT must hold: the lock, plus the CUDA lock for cuda."""
    pins = lockfile.pins(DEPLOY / "requirements.lock")
    if VARIANT == "cuda":
        pins |= lockfile.pins(DEPLOY / "requirements-cuda.lock")
    return pins


def check_the_install(tmp_path: Path, venv: Path, checkpoint: Path) -> None:
    started = time.monotonic()
    context = tmp_path / "context"
    dockerignore.copy_context(REPO, dockerignore.patterns(REPO / ".dockerignore"), context)
    build_env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    build_env["PYTHON"] = sys.executable  # creates a venv of the base interpreter, no site packages

    runs = builder_runs()
    assert [argv[:2] for argv in runs] == [["sh", "deploy/install.sh"]] * 2
    step_s = []
    for argv in runs:
        argv = [str(venv) if a == "/opt/venv" else a for a in argv]
        step_started = time.monotonic()
        proc = run(argv, context, build_env, INSTALL_TIMEOUT_S)
        step_s.append(time.monotonic() - step_started)
        if "--require-bundled-model" in argv and not BUNDLED_MODEL.is_file():
            # Until the default model is trained the image cannot be built, and the script says so in
            # its last step, after installing, `pip check` and the import check have passed.
            assert proc.returncode != 0 and "bundled default model is missing" in proc.stderr, proc.stderr
            assert "contract:" in proc.stdout, proc.stdout
            continue
        assert proc.returncode == 0, f"{shlex.join(argv)}\n{proc.stdout}\n{proc.stderr}"
    install_s = time.monotonic() - started

    # A fresh venv: no system site packages; everything in it is exactly the pinned set.
    cfg = (venv / "pyvenv.cfg").read_text()
    assert "include-system-site-packages = false" in cfg
    py = str(venv / "bin" / "python")
    freeze = run([py, "-m", "pip", "list", "--format=freeze", "--exclude", "pvit6d"], tmp_path, build_env, 60)
    installed = {lockfile.normalise(n): v.split("+")[0]
                 for n, v in (line.split("==") for line in freeze.stdout.split())}
    assert installed == pinned_set(), set(installed.items()) ^ set(pinned_set().items())

    # timm builds the hybrids' stem in the installed venv, torchvision's C++ operators run beside
    # this torch (the failure of a mismatched pair is 'operator torchvision::nms does not exist').
    stem = run([py, "-c", "import torch, torchvision, timm\n"
                "from pvit6d.models.cnn_stem import EfficientNetStem\n"
                "box = torch.tensor([[0.0, 0.0, 1.0, 1.0]] * 2)\n"
                "assert torchvision.ops.nms(box, torch.tensor([0.9, 0.8]), 0.5).tolist() == [0]\n"
                "out = EfficientNetStem('efficientnet_lite0').eval()(torch.zeros(1, 3, 64, 64))\n"
                "print(torch.__version__, torchvision.__version__, timm.__version__, tuple(out.shape))"],
               tmp_path, build_env, 120)
    assert stem.returncode == 0, stem.stderr
    assert stem.stdout.split()[-4:] == ["(1,", "112,", "4,", "4)"], stem.stdout

    # The installed package is what runs (not the source tree), with its contract beside it.
    where = run([py, "-c", "import service, pvit6d.grpc_stubs as g; print(service.__file__); print(g.protos_dir())"],
                tmp_path, build_env, 60)
    assert where.returncode == 0, where.stderr
    for line in where.stdout.split():
        assert Path(line).resolve().is_relative_to(venv.resolve()), line

    # Start it as the image does: the runtime ENV, the ENTRYPOINT, an empty working folder.
    tmp = tmp_path / "tmp"
    tmp.mkdir()
    env = runtime_env(venv, tmp)
    http_port, grpc_port = free_port(), free_port()
    env.update({"PVIT6D_CHECKPOINT": str(checkpoint), "PVIT6D_HOST": "127.0.0.1",
                "PVIT6D_HTTP_PORT": str(http_port), "PVIT6D_GRPC_PORT": str(grpc_port), "PVIT6D_DEVICE": "cpu",
                "PVIT6D_PRECISION": "fp32", "PVIT6D_WARMUP_BATCH_SIZES": "1", "PVIT6D_TORCH_THREADS": "1",
                "PVIT6D_LOG_LEVEL": "info"})
    _, stages = dockerfile.stages(REPO / "Dockerfile")
    entrypoint = stages[-1].all("ENTRYPOINT")[0].exec_form()
    argv = [py, *entrypoint[1:]]
    workdir = tmp_path / "workdir"
    workdir.mkdir()
    log = tmp_path / "service.log"
    url = f"http://127.0.0.1:{http_port}"
    with open(log, "wb") as out:
        proc = subprocess.Popen(argv, cwd=workdir, env=env, stdout=out, stderr=subprocess.STDOUT)
    try:
        deadline = time.monotonic() + 120
        while True:
            assert proc.poll() is None, log.read_text()
            try:
                if httpx.get(url + "/healthz/ready", timeout=2).status_code == 200:
                    break
            except httpx.TransportError:
                pass
            assert time.monotonic() < deadline, "not ready within 120 s\n" + log.read_text()
            time.sleep(0.2)

        image = images.png(images.scene(3))
        request = json.dumps({"camera": images.CAMERA, "detections": DETECTIONS})
        answer = httpx.post(url + "/v1/poses", timeout=60, files={"image": ("scene.png", image, "image/png")},
                            data={"request": request})
        assert answer.status_code == 200, answer.text
        body = answer.json()
        assert len(body["poses"]) + len(body["rejected"]) == len(DETECTIONS)
        assert body["poses"], body
        pose = body["poses"][0]
        assert len(pose["R"]) == 9 and len(pose["t"]) == 3 and 0.0 <= pose["confidence"] <= 1.0
        with GrpcPoseClient(f"127.0.0.1:{grpc_port}") as rpc:
            assert len(rpc.estimate(image, images.CAMERA, DETECTIONS)["poses"]) == len(body["poses"])

        # The image's HEALTHCHECK command, with the venv's python.
        check = stages[-1].all("HEALTHCHECK")[0].exec_form()
        check = [py, str(DEPLOY / "healthcheck.py"), *check[2:]]
        hc = run(check, workdir, env, 30)
        assert hc.returncode == 0, hc.stderr

        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=35) == 0, log.read_text()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    steps = ", ".join(f"{argv[3]} {t:.0f} s" for argv, t in zip(runs, step_s, strict=True))
    print(f"install {install_s:.0f} s ({steps}), total {time.monotonic() - started:.0f} s")
