"""requirements-dev.lock pins the development install: the venv that `make venv` builds (and that runs
these tests) must hold exactly the locked versions, and nothing the lock does not name."""

from __future__ import annotations

import sys
import sysconfig
from importlib import metadata
from pathlib import Path

import pytest

from tests.deploy import lockfile

REPO = Path(__file__).resolve().parents[1]
LOCK = REPO / "requirements-dev.lock"
UNPINNED = {"pip", "setuptools", "wheel", "pvit6d"}  # pip freeze leaves these out; pvit6d is the project


def test_the_lock_is_well_formed_and_pins_the_model_stack():
    pins = lockfile.pins(LOCK)
    for name in ("torch", "torchvision", "numpy", "opencv-python-headless", "trimesh", "pyrender-maintained"):
        assert name in pins, f"{name} is not pinned in {LOCK.name}"
    assert pins["torch"] == "2.14.1", "the Makefile installs torch 2.14.1; the lock must agree"


@pytest.mark.skipif(Path(sys.prefix).resolve() != (REPO / ".venv").resolve(),
                    reason="only the venv that `make venv` builds from the lock is checked against it")
def test_the_running_venv_holds_exactly_the_locked_versions():
    pins = lockfile.pins(LOCK)
    # site-packages only: sys.path can also hold vendored copies (setuptools puts its _vendor/ there once
    # imported), which are not what pip installed.
    site = sorted({sysconfig.get_paths()["purelib"], sysconfig.get_paths()["platlib"]})
    installed = {lockfile.normalise(d.metadata["Name"]): d.version for d in metadata.distributions(path=site)}
    wrong = {n: (v, pins[n]) for n, v in installed.items() if n in pins and pins[n] != v}
    unlocked = sorted(n for n in installed if n not in pins and n not in UNPINNED)
    missing = sorted(n for n in pins if n not in installed)
    assert not wrong, f"installed vs locked versions differ: {wrong}"
    assert not unlocked, f"installed but not in {LOCK.name}: {unlocked}"
    assert not missing, f"locked but not installed: {missing}"
