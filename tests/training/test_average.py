import json

import pytest
import torch

from pvit6d.cli import main
from pvit6d.models.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from pvit6d.models.pvit6d import create_model
from pvit6d.objects import ObjectRegistry
from pvit6d.training.average import average_checkpoints, average_state
from tests.data.synthetic_bop import write_models


@pytest.fixture()
def registry(tmp_path):
    write_models(tmp_path / "models")
    return ObjectRegistry.from_models_dir(tmp_path / "models")


def _saved(tmp_path, registry, name: str, seed: int, variant: str = "xxs"):
    torch.manual_seed(seed)
    return save_checkpoint(tmp_path / name, create_model(variant, len(registry)).eval(), registry.to_metadata(),
                           extra={"name": "unit"})


def test_the_average_holds_the_mean_of_every_weight_and_names_its_sources(tmp_path, registry):
    a, b = _saved(tmp_path, registry, "a", 0), _saved(tmp_path, registry, "b", 1)
    out = average_checkpoints([a, b], tmp_path / "avg")
    avg, ca, cb = load_checkpoint(out), load_checkpoint(a), load_checkpoint(b)
    sa, sb = ca.model.state_dict(), cb.model.state_dict()
    differing = 0
    for key, value in avg.model.state_dict().items():
        torch.testing.assert_close(value, (sa[key] + sb[key]) / 2, rtol=0, atol=1e-6)
        differing += not torch.equal(sa[key], sb[key])
    assert differing > 10, "the two inputs should differ"
    assert avg.sidecar["name"] == "unit" and avg.calibration is None
    assert [s["sha256"] for s in avg.sidecar["averaged_from"]] == [ca.sidecar["weights"]["sha256"],
                                                                 cb.sidecar["weights"]["sha256"]]


def test_the_average_of_copies_is_the_model_itself(tmp_path, registry):
    a = _saved(tmp_path, registry, "a", 3)
    copy = tmp_path / "copy"
    copy.mkdir()
    for f in a.iterdir():
        (copy / f.name).write_bytes(f.read_bytes())
    model, avg = load_checkpoint(a).model, load_checkpoint(average_checkpoints([a, copy], tmp_path / "avg")).model
    x, idx = torch.randn(2, 3, 128, 128), torch.tensor([0, 1])
    with torch.inference_mode():
        for p, q in zip(model(x, idx), avg(x, idx), strict=True):
            assert (p is None and q is None) or torch.equal(p, q)


def test_integer_buffers_come_from_the_first_checkpoint():
    states = [{"w": torch.tensor([1.0, 2.0]), "n": torch.tensor(5)},
              {"w": torch.tensor([3.0, 6.0]), "n": torch.tensor(9)}]
    out = average_state(states)
    assert torch.equal(out["w"], torch.tensor([2.0, 4.0])) and int(out["n"]) == 5 and out["n"].dtype == torch.int64


def test_checkpoints_that_do_not_fit_together_are_refused(tmp_path, registry):
    a, other_net = _saved(tmp_path, registry, "a", 0), _saved(tmp_path, registry, "xs", 0, variant="xs")
    with pytest.raises(CheckpointError, match="network config differ"):
        average_checkpoints([a, other_net], tmp_path / "avg")
    renamed = _saved(tmp_path, registry, "renamed", 1)
    sidecar = json.loads((renamed / "model.json").read_text())
    sidecar["objects"][0]["name"] = "another part"
    (renamed / "model.json").write_text(json.dumps(sidecar))
    with pytest.raises(CheckpointError, match="objects differ"):
        average_checkpoints([a, renamed], tmp_path / "avg")
    with pytest.raises(ValueError, match="two or more checkpoints, got 1"):
        average_checkpoints([a], tmp_path / "avg")
    with pytest.raises(ValueError, match="is one of the inputs"):
        average_checkpoints([a, renamed], a)
    assert not (tmp_path / "avg").exists()


def test_the_command_line_writes_the_average(tmp_path, registry, capsys):
    a, b = _saved(tmp_path, registry, "a", 0), _saved(tmp_path, registry, "b", 1)
    assert main(["average", str(a), str(b), "--out", str(tmp_path / "avg")]) == 0
    assert "average of 2 checkpoints" in capsys.readouterr().out
    assert load_checkpoint(tmp_path / "avg").sidecar["averaged_from"][1]["path"] == str(b)
    assert main(["average", str(a), "--out", str(tmp_path / "one")]) == 2
