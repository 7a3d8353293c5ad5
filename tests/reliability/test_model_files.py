"""Model files that must never be trusted, against `python -m service` in its own process.

- A pickle whose unpickling would create a marker file (the classic code-execution payload), placed
  where the weights go (with a sidecar checksum that matches it, so only the format stops it), as a
  torch.save() zip archive, as a weights file the sidecar points to, and beside a good checkpoint:
  the marker never appears; the bad checkpoints keep the service not ready, the good one serves.
- Weights whose checksum does not match the sidecar: the service starts, stays not ready (REST,
  gRPC health, pose requests 503 / UNAVAILABLE not_ready) and says why in one ERROR log line.
- A calibration (calibration.json, per-object thresholds) edited after `save_calibration` recorded
  its checksum: the same; the copy that was not edited serves its calibration.
"""

from __future__ import annotations

import hashlib
import json
import pickle
import shutil
import time
import zipfile
from pathlib import Path

import httpx
import pytest

from pvit6d.client import GrpcPoseClient, PoseServiceError
from tests.reliability.conftest import real_server_env
from tests.reliability.service_process import ServiceProcess
from tests.service import images
from tests.service.calibrations import STUB_TABLE, calibrated_copy

pytestmark = pytest.mark.reliability

STARTUP_S = 90


class Payload:
    """Unpickling this calls open(marker, 'w'): the file appears if the pickle is ever executed."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (open, (str(self.marker), "w"))


def copy_checkpoint(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    return dst


def set_weights(ckpt: Path, name: str, data: bytes) -> None:
    """Write `data` as the weights file `name` and make the sidecar point to it with its true checksum."""
    (ckpt / name).write_bytes(data)
    sidecar = json.loads((ckpt / "model.json").read_text())
    sidecar["weights"] = {"file": name, "sha256": hashlib.sha256(data).hexdigest(), "bytes": len(data)}
    (ckpt / "model.json").write_text(json.dumps(sidecar))


def torch_zip(pickled: bytes) -> bytes:
    """The layout of a torch.save() archive (archive/data.pkl) holding `pickled`."""
    import io

    out = io.BytesIO()
    with zipfile.ZipFile(out, "w") as z:
        z.writestr("archive/data.pkl", pickled)
        z.writestr("archive/version", "3\n")
    return out.getvalue()


def start(ckpt: Path, log: Path) -> ServiceProcess:
    return ServiceProcess(log, real_server_env(ckpt, log_level="info")).start(wait_ready=False)


def wait_loaded(proc: ServiceProcess) -> None:
    """Until the engine has either become ready or logged why it cannot."""
    deadline = time.monotonic() + STARTUP_S
    while time.monotonic() < deadline:
        if "stays not ready" in proc.log() or "; ready" in proc.log():
            return
        time.sleep(0.1)
    raise TimeoutError(proc.log())


def not_ready_everywhere(proc: ServiceProcess) -> bool:
    ready = httpx.get(proc.http_url + "/healthz/ready", timeout=10)
    live = httpx.get(proc.http_url + "/healthz/live", timeout=10)
    with GrpcPoseClient(proc.grpc_target, timeout_s=10) as rpc:
        grpc_ready = rpc.ready("")
        try:
            rpc.estimate(images.png(images.scene(0)), images.CAMERA, [{"obj_id": 1, "bbox": [10, 10, 30, 30]}])
            refused = False
        except PoseServiceError as exc:
            refused = (exc.status, exc.code) == ("UNAVAILABLE", "not_ready")
    return (ready.status_code == 503 and ready.json()["error"]["code"] == "not_ready" and live.status_code == 200
            and not grpc_ready and refused)


def test_a_malicious_pickle_is_never_executed(checkpoint_dir, tmp_path, figures):
    marker = tmp_path / "PWNED"
    payload = pickle.dumps(Payload(marker))
    control = tmp_path / "control"
    pickle.loads(pickle.dumps(Payload(control)))  # the payload is live: unpickled, it runs
    assert control.exists()
    cases = {}
    bad = copy_checkpoint(checkpoint_dir, tmp_path / "pickle-as-safetensors")
    set_weights(bad, "model.safetensors", payload)
    cases["pickle as model.safetensors"] = bad
    bad = copy_checkpoint(checkpoint_dir, tmp_path / "torch-zip")
    set_weights(bad, "model.safetensors", torch_zip(payload))
    cases["torch.save archive as model.safetensors"] = bad
    bad = copy_checkpoint(checkpoint_dir, tmp_path / "sidecar-to-pickle")
    set_weights(bad, "model.pt", torch_zip(payload))
    cases["sidecar pointing to model.pt"] = bad
    good = copy_checkpoint(checkpoint_dir, tmp_path / "pickles-beside")
    for name in ("model.pt", "pytorch_model.bin", "model.pkl", "model.ckpt"):
        (good / name).write_bytes(torch_zip(payload) if name != "model.pkl" else payload)
    results = {}
    for name, ckpt in cases.items():
        proc = start(ckpt, tmp_path / f"{ckpt.name}.log")
        try:
            wait_loaded(proc)
            time.sleep(1.0)
            results[name] = (not_ready_everywhere(proc), proc.log())
        finally:
            proc.stop()
    proc = start(good, tmp_path / "good.log")
    try:
        proc.wait_ready(STARTUP_S)
        good_serves = httpx.get(proc.http_url + "/healthz/ready", timeout=10).status_code == 200
    finally:
        proc.stop()
    executed = marker.exists()
    refused = {name: ok and "stays not ready" in log and "CheckpointError" in log
               for name, (ok, log) in results.items()}
    ok = not executed and all(refused.values()) and good_serves
    figures.record("malicious_pickle", passed=ok,
                   measured=f"{len(cases)} checkpoints carrying a pickle payload (checksums matching): payload "
                            f"executed: {'YES' if executed else 'never'}; {sum(refused.values())}/{len(cases)} kept "
                            f"the service not ready with a CheckpointError log line; a good checkpoint with pickles "
                            f"beside it: {'served (pickles ignored)' if good_serves else 'NOT served'}",
                   executed=executed)
    assert not executed, "the pickle payload ran"
    assert all(refused.values()), {k: v[1][-2000:] for k, v in results.items()}
    assert good_serves


def test_a_checksum_mismatch_keeps_the_service_not_ready_with_one_clear_log_line(checkpoint_dir, tmp_path, figures):
    bad = copy_checkpoint(checkpoint_dir, tmp_path / "tampered")
    weights = bad / "model.safetensors"
    data = bytearray(weights.read_bytes())
    data[len(data) // 2] ^= 0x01  # one bit flipped in the middle of the tensors
    weights.write_bytes(bytes(data))
    proc = start(bad, tmp_path / "server.log")
    try:
        wait_loaded(proc)
        states = []
        for _ in range(3):  # it stays so
            states.append(not_ready_everywhere(proc))
            time.sleep(0.5)
        log = proc.log()
    finally:
        rc = proc.stop()
    lines = [ln for ln in log.splitlines() if " ERROR " in ln]
    clear = (len(lines) == 1 and "stays not ready" in lines[0] and "checksum mismatch" in lines[0]
             and str(weights) in lines[0] and "Traceback" not in log)
    ok = all(states) and clear and rc == 0
    figures.record("checksum_mismatch", passed=ok,
                   measured=f"one bit flipped in the weights: not ready on REST, gRPC health and pose requests for "
                            f"{len(states) * 0.5:.1f} s while live; {len(lines)} ERROR line: "
                            f"\"{lines[0].split(': ', 1)[-1][:110] if lines else ''}...\"; graceful exit {rc}",
                   error_lines=len(lines))
    assert all(states)
    assert clear, log[-3000:]
    assert rc == 0


def test_a_tampered_calibration_keeps_the_service_not_ready_with_one_clear_log_line(checkpoint_dir, tmp_path, figures):
    good = calibrated_copy(checkpoint_dir, tmp_path / "calibrated", STUB_TABLE)
    bad = copy_checkpoint(good, tmp_path / "tampered")
    path = bad / "calibration.json"
    data = json.loads(path.read_text())
    data["calibrations"][0]["objects"]["2"]["threshold"] = 0.05  # object 2 gets a threshold it never earned
    path.write_text(json.dumps(data, indent=1) + "\n")
    proc = start(bad, tmp_path / "tampered.log")
    try:
        wait_loaded(proc)
        states = []
        for _ in range(3):
            states.append(not_ready_everywhere(proc))
            time.sleep(0.5)
        log = proc.log()
    finally:
        rc = proc.stop()
    proc = start(good, tmp_path / "good.log")
    try:
        proc.wait_ready(STARTUP_S)
        serving = httpx.get(proc.http_url + "/v1/model", timeout=10).json()["serving"]
        good_serves = (serving["min_confidence"], serving["min_precision"]) == (None, 0.9)
    finally:
        proc.stop()
    lines = [ln for ln in log.splitlines() if " ERROR " in ln]
    clear = (len(lines) == 1 and "stays not ready" in lines[0] and "checksum mismatch" in lines[0]
             and str(path) in lines[0] and "Traceback" not in log)
    ok = all(states) and clear and rc == 0 and good_serves
    figures.record("calibration_tampered", passed=ok,
                   measured=f"one threshold edited in calibration.json: not ready on REST, gRPC health and pose "
                            f"requests for {len(states) * 0.5:.1f} s while live; {len(lines)} ERROR line: "
                            f"\"{lines[0].split(': ', 1)[-1][:110] if lines else ''}...\"; graceful exit {rc}; the "
                            f"untouched copy {'serves its calibration (0.9)' if good_serves else 'does NOT serve'}",
                   error_lines=len(lines))
    assert all(states)
    assert clear, log[-3000:]
    assert rc == 0 and good_serves
