"""Reading the lock files (deploy/requirements*.lock, requirements-dev.lock): `name==version` lines,
names normalised as pip does."""

from __future__ import annotations

import re
from pathlib import Path


class LockFileError(ValueError):
    """A line of a lock file that is not an exact pin."""


def normalise(name: str) -> str:
    """PEP 503 name: 'Jinja2' -> 'jinja2', 'typing_extensions' -> 'typing-extensions'."""
    return re.sub(r"[-_.]+", "-", name).lower()


def pins(path: Path) -> dict[str, str]:
    """{normalised name: version} of every pin in `path`."""
    out: dict[str, str] = {}
    for number, raw in enumerate(path.read_text().splitlines(), start=1):
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        m = re.fullmatch(r"([A-Za-z0-9][A-Za-z0-9._-]*)==([A-Za-z0-9.+!_-]+)", line)
        if m is None:
            raise LockFileError(f"{path}:{number}: expected NAME==VERSION, got {raw!r}")
        name = normalise(m.group(1))
        if name in out:
            raise LockFileError(f"{path}:{number}: {name} is pinned twice")
        out[name] = m.group(2)
    return out
