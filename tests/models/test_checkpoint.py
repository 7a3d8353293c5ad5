import json
import os
import pickle

import pytest
import torch

from pvit6d.models.checkpoint import CheckpointError, load_checkpoint, save_checkpoint, sha256_file
from pvit6d.models.pvit6d import create_model
from pvit6d.objects import ObjectRegistry
from tests.data.synthetic_bop import write_models


@pytest.fixture()
def registry(tmp_path):
    write_models(tmp_path / "models")
    return ObjectRegistry.from_models_dir(tmp_path / "models")


@pytest.mark.parametrize("amodal_head", [False, True])
def test_round_trip_gives_identical_outputs(tmp_path, registry, amodal_head):
    torch.manual_seed(0)
    model = create_model("xxs", len(registry), scca="conv-q", amodal_head=amodal_head).eval()
    folder = save_checkpoint(tmp_path / "ckpt", model, registry.to_metadata(), extra={"name": "unit"})
    assert sorted(p.name for p in folder.iterdir()) == ["model.json", "model.safetensors"]
    ckpt = load_checkpoint(folder)
    assert ckpt.config == model.config
    assert ckpt.sidecar["name"] == "unit"
    assert [o["id"] for o in ckpt.objects] == list(registry.ids)
    assert ckpt.objects[0]["diameter"] == pytest.approx(registry[registry.ids[0]].diameter)
    x = torch.randn(2, 3, 128, 128)
    idx = torch.tensor([0, 1])
    with torch.inference_mode():
        for a, b in zip(model(x, idx), ckpt.model(x, idx), strict=True):
            assert (a is None and b is None) or torch.equal(a, b)
    assert load_checkpoint(folder / "model.json").config == model.config


def test_abs_pos_round_trips(tmp_path, registry):
    torch.manual_seed(0)
    model = create_model("xxs", len(registry), abs_pos=True).eval()
    ckpt = load_checkpoint(save_checkpoint(tmp_path / "ckpt", model, registry.to_metadata()))
    assert ckpt.config.abs_pos and ckpt.model.backbone.pos_embed is not None
    assert torch.equal(ckpt.model.backbone.pos_embed, model.backbone.pos_embed)


def test_checksum_mismatch_is_refused(tmp_path, registry):
    folder = save_checkpoint(tmp_path / "ckpt", create_model("xxs", len(registry)), registry.to_metadata())
    weights = folder / "model.safetensors"
    data = bytearray(weights.read_bytes())
    data[-1] ^= 0xFF
    weights.write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match="checksum mismatch"):
        load_checkpoint(folder)


class _Exploit:
    def __reduce__(self):
        return (os.system, ("touch pwned_by_pickle",))


def test_a_pickle_is_never_executed(tmp_path, registry, monkeypatch):
    """A pickle in place of the weights, with a matching checksum, fails to load and runs nothing."""
    monkeypatch.chdir(tmp_path)
    folder = save_checkpoint(tmp_path / "ckpt", create_model("xxs", len(registry)), registry.to_metadata())
    weights = folder / "model.safetensors"
    weights.write_bytes(pickle.dumps({"w": _Exploit()}))
    sidecar = json.loads((folder / "model.json").read_text())
    sidecar["weights"]["sha256"] = sha256_file(weights)
    (folder / "model.json").write_text(json.dumps(sidecar))
    with pytest.raises(CheckpointError, match="cannot read weights"):
        load_checkpoint(folder)
    assert not (tmp_path / "pwned_by_pickle").exists()


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda s: s.update(format="other"), "not a pvit6d.checkpoint"),
        (lambda s: s["model"].update(depth=3), "unknown PViT-6D config keys"),
        (lambda s: s.update(objects=s["objects"][:1]), "objects for a model of 2 classes"),
        (lambda s: s.pop("weights"), "malformed"),
    ],
)
def test_bad_sidecars_say_what_is_wrong(tmp_path, registry, edit, message):
    folder = save_checkpoint(tmp_path / "ckpt", create_model("xxs", len(registry)), registry.to_metadata())
    sidecar = json.loads((folder / "model.json").read_text())
    edit(sidecar)
    (folder / "model.json").write_text(json.dumps(sidecar))
    with pytest.raises(CheckpointError, match=message):
        load_checkpoint(folder)


def test_missing_files(tmp_path, registry):
    with pytest.raises(CheckpointError, match="sidecar not found"):
        load_checkpoint(tmp_path / "nothing")
    folder = save_checkpoint(tmp_path / "ckpt", create_model("xxs", len(registry)), registry.to_metadata())
    (folder / "model.safetensors").unlink()
    with pytest.raises(CheckpointError, match="weights not found"):
        load_checkpoint(folder)
