"""Every Python name the READMEs promise can be imported.

The docs are scanned when the tests run (they change, modules move): inline code spans holding a
dotted name `pvit6d.x.y` (a module, or a module's attribute, or an attribute's attribute) and, anywhere
in the text, `from pvit6d.x import a, b` / `import pvit6d.x` statements. Names of the gRPC package
(`package` of the .proto files, e.g. `pvit6d.v1.PoseEstimation`) and file names (`pvit6d.env`) are not
Python names and are left out.
"""

from __future__ import annotations

import importlib
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

REPO = Path(__file__).resolve().parents[1]
DOCS = ("README.md", "service/README.md", "deploy/README.md", "TRAINING.md", "BENCHMARKS.md")
FILE_SUFFIXES = {"env", "json", "toml", "yaml", "yml", "md", "py", "proto", "lock", "txt", "png", "csv"}

_FENCE = re.compile(r"^\s*```.*?^\s*```", re.S | re.M)
_CODE_SPAN = re.compile(r"(`+)(.+?)\1", re.S)
_TOKEN = re.compile(r"(?<![\w./-])pvit6d[\w.-]*")
_DOTTED = re.compile(r"pvit6d(?:\.[A-Za-z_]\w*)+")
_ALIASED = r"\w+(?:\s+as\s+\w+)?"
_FROM_IMPORT = re.compile(rf"\bfrom\s+(pvit6d(?:\.\w+)*)\s+import\s+\(?\s*({_ALIASED}(?:\s*,\s*{_ALIASED})*)")
_IMPORT = re.compile(r"(?<![\w.])import\s+(pvit6d(?:\.\w+)*)")


@dataclass(frozen=True)
class Mention:
    """A dotted Python name and where a doc mentions it."""

    name: str
    where: str


def grpc_packages() -> set[str]:
    """The `package` of every .proto under protos/ (gRPC names, not Python ones)."""
    found = set()
    for proto in (REPO / "protos").rglob("*.proto"):
        found.update(re.findall(r"^package\s+([\w.]+)\s*;", proto.read_text(), re.M))
    return found


def _line(text: str, offset: int) -> int:
    return text.count("\n", 0, offset) + 1


def mentions(text: str, doc: str, skip_prefixes: set[str]) -> list[Mention]:
    """The Python names `text` promises, in order of appearance."""
    out: list[Mention] = []
    for m in _FROM_IMPORT.finditer(text):
        for item in m.group(2).split(","):
            out.append(Mention(f"{m.group(1)}.{item.split()[0]}", f"{doc}:{_line(text, m.start())}"))
    for m in _IMPORT.finditer(text):
        out.append(Mention(m.group(1), f"{doc}:{_line(text, m.start())}"))
    prose = _FENCE.sub(lambda f: "\n" * f.group(0).count("\n"), text)  # keep line numbers
    for span in _CODE_SPAN.finditer(prose):
        for tok in _TOKEN.finditer(span.group(2)):
            name = tok.group(0).rstrip(".")
            if not _DOTTED.fullmatch(name) or name.rsplit(".", 1)[1] in FILE_SUFFIXES:
                continue
            if any(name == p or name.startswith(p + ".") for p in skip_prefixes):
                continue
            out.append(Mention(name, f"{doc}:{_line(prose, span.start())}"))
    return out


def resolve(name: str) -> Any:
    """Import the longest module prefix of `name`, then follow the rest as attributes.
    Raises ImportError / AttributeError when the name does not exist."""
    parts = name.split(".")
    for i in range(len(parts), 0, -1):
        module_name = ".".join(parts[:i])
        try:
            obj = importlib.import_module(module_name)
        except ModuleNotFoundError as exc:
            if i > 1 and exc.name is not None and (module_name + ".").startswith(exc.name + "."):
                continue  # this prefix is not a module: the rest are attributes
            raise
        for attr in parts[i:]:
            try:
                obj = getattr(obj, attr)
            except AttributeError:
                raise AttributeError(f"{'.'.join(parts[:i])} has no {'.'.join(parts[i:])!r}") from None
        return obj
    raise ImportError(name)


def doc_mentions() -> list[Mention]:
    """One mention per distinct name over all DOCS (the first place it appears)."""
    skip = grpc_packages()
    seen: dict[str, Mention] = {}
    for doc in DOCS:
        path = REPO / doc
        if path.is_file():
            for m in mentions(path.read_text(encoding="utf-8"), doc, skip):
                seen.setdefault(m.name, m)
    return list(seen.values())


DOC_MENTIONS = doc_mentions()


def test_the_documents_exist_and_name_something():
    missing = [d for d in DOCS if not (REPO / d).is_file()]
    assert not missing, f"documents scanned by this test are gone (update DOCS): {missing}"
    assert DOC_MENTIONS, "no `pvit6d.x` name found in the docs: the scan is broken"


@pytest.mark.parametrize("mention", DOC_MENTIONS, ids=[m.name for m in DOC_MENTIONS])
def test_every_name_the_docs_mention_can_be_imported(mention: Mention):
    try:
        resolve(mention.name)
    except (ImportError, AttributeError) as exc:
        pytest.fail(f"{mention.where} mentions `{mention.name}`, which does not exist: {exc}")


def test_the_scan_finds_names_and_leaves_out_files_and_grpc_names():
    text = (
        "Use `pvit6d.models.build_backbone(variant)` or `pvit6d.nope.thing`.\n"
        "Files: `deploy/pvit6d.env`, `pvit6d.json`, `pvit6d.egg-info`; gRPC: `pvit6d.v1.PoseEstimation`.\n"
        "```\nfrom pvit6d.client import HttpPoseClient, GrpcPoseClient as G\n"
        '{"format": "pvit6d.checkpoint"}\n```\n'
        '    python -c "import pvit6d.metrics; from pvit6d.objects import ObjectRegistry as R"\n'
    )
    found = [m.name for m in mentions(text, "x.md", {"pvit6d.v1"})]
    assert sorted(found) == sorted([
        "pvit6d.client.HttpPoseClient", "pvit6d.client.GrpcPoseClient", "pvit6d.objects.ObjectRegistry",
        "pvit6d.metrics", "pvit6d.models.build_backbone", "pvit6d.nope.thing"])
    assert next(m for m in mentions(text, "x.md", set()) if m.name == "pvit6d.v1.PoseEstimation").where == "x.md:2"
    assert "pvit6d.v1" in grpc_packages()


def test_resolve_refuses_names_that_do_not_exist():
    assert resolve("pvit6d.models.build_backbone") is importlib.import_module("pvit6d.models.mvitv2").build_backbone
    assert resolve("pvit6d.inference.PoseEstimator.from_checkpoint") is not None
    with pytest.raises(AttributeError, match=r"pvit6d has no 'nope\.thing'"):
        resolve("pvit6d.nope.thing")
    with pytest.raises(AttributeError, match="no 'no_such_function'"):
        resolve("pvit6d.models.no_such_function")


def test_pvit6d_models_exports_what_the_docs_document():
    models = importlib.import_module("pvit6d.models")
    for name in ("build_backbone", "create_model", "load_checkpoint", "save_checkpoint", "Checkpoint",
                 "PViT6DConfig", "MViTv2Config"):
        assert name in models.__all__, name
    missing = [n for n in models.__all__ if not hasattr(models, n)]
    assert not missing, f"pvit6d.models.__all__ names what it does not hold: {missing}"
    assert len(set(models.__all__)) == len(models.__all__)
