"""deploy/requirements.lock pins every runtime dependency of pyproject.toml, within its ranges, and a
torchvision that pairs with its torch; the CUDA lock adds only the CUDA libraries. (That the pinned
set installs, is closed and consistent is shown by test_install_script.py, which installs it.)"""

from __future__ import annotations

import pytest
import tomllib
from packaging.requirements import Requirement
from packaging.version import Version

from tests.deploy import lockfile
from tests.deploy.conftest import DEPLOY, REPO


def project_requirements() -> list[Requirement]:
    data = tomllib.loads((REPO / "pyproject.toml").read_text())
    return [Requirement(r) for r in data["project"]["dependencies"]]


def test_every_runtime_dependency_is_pinned_inside_its_range():
    pins = lockfile.pins(DEPLOY / "requirements.lock")
    for req in project_requirements():
        name = lockfile.normalise(req.name)
        assert name in pins, f"{req.name} (pyproject.toml) is not pinned in deploy/requirements.lock"
        assert req.specifier.contains(pins[name], prereleases=True), \
            f"{req.name}=={pins[name]} is outside pyproject.toml's {req.specifier}"


def test_the_build_tools_torch_and_torchvision_are_pinned_for_both_variants():
    pins = lockfile.pins(DEPLOY / "requirements.lock")
    assert {"pip", "setuptools", "torch", "torchvision", "timm"} <= set(pins)
    build = tomllib.loads((REPO / "pyproject.toml").read_text())["build-system"]["requires"]
    setuptools = next(Requirement(r) for r in build if Requirement(r).name == "setuptools")
    assert setuptools.specifier.contains(pins["setuptools"])
    # no local label: 2.14.1 matches the CPU build (2.14.1+cpu) and PyPI's CUDA build alike, and so
    # does torchvision's pin (install.sh takes both from torch's index)
    assert "+" not in pins["torch"] and "+" not in pins["torchvision"]


def test_torchvision_is_the_release_made_for_the_pinned_torch():
    # PyTorch's release pairs: torch 2.N goes with torchvision 0.(N+15) (2.0 / 0.15 ... 2.14 / 0.29);
    # torchvision's compiled operators load only beside the torch release they were built for.
    pins = lockfile.pins(DEPLOY / "requirements.lock")
    torch, vision = Version(pins["torch"]), Version(pins["torchvision"])
    assert torch.major == 2 and vision.major == 0, (torch, vision)
    assert vision.minor == torch.minor + 15, f"torchvision {vision} does not pair with torch {torch}"


def test_the_cuda_lock_only_adds_cuda_libraries():
    pins = lockfile.pins(DEPLOY / "requirements.lock")
    cuda = lockfile.pins(DEPLOY / "requirements-cuda.lock")
    assert cuda and not set(cuda) & set(pins), sorted(set(cuda) & set(pins))
    assert any(n.startswith("nvidia-cudnn") for n in cuda) and "triton" in cuda
    for name in cuda:
        assert name.startswith(("nvidia-", "cuda-")) or name == "triton", name


def test_a_malformed_lock_line_is_refused(tmp_path):
    bad = tmp_path / "bad.lock"
    bad.write_text("numpy>=1.26\n")
    with pytest.raises(lockfile.LockFileError, match=r"bad\.lock:1: expected NAME==VERSION"):
        lockfile.pins(bad)
