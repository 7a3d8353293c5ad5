"""`pvit6d calibrate` end to end with the bundled model on the LM-O slice (a test of the command only: the
bundled model's own calibration comes from renderings, never from these images)."""

from __future__ import annotations

import contextlib
import io
import json
import shutil
from pathlib import Path

import pytest

from pvit6d.calibration import CalibrationSet, calibrate, wilson_lower_bound
from pvit6d.cli import main as cli_main
from pvit6d.evaluation import calibrate as calibrate_module
from pvit6d.evaluation.evaluate import ScoredSplit, calibration_check, predict_and_score, split_poses
from pvit6d.inference import DEFAULT_CHECKPOINT, PoseEstimator
from pvit6d.models.checkpoint import load_checkpoint


@pytest.fixture(scope="module")
def scored(lmo_dir, tmp_path_factory) -> tuple[ScoredSplit, Path]:
    """One prediction of the slice with a copy of the bundled model (without its calibration)."""
    out = tmp_path_factory.mktemp("calibrate")
    ckpt = shutil.copytree(DEFAULT_CHECKPOINT, out / "model")
    (ckpt / "calibration.json").unlink(missing_ok=True)
    sidecar = json.loads((ckpt / "model.json").read_text())
    sidecar.pop("calibration", None)
    (ckpt / "model.json").write_text(json.dumps(sidecar))
    return predict_and_score(PoseEstimator.from_checkpoint(ckpt), lmo_dir), ckpt


@pytest.fixture(scope="module")
def calibrated(scored, lmo_dir, tmp_path_factory) -> tuple[Path, str, Path]:
    """The command run for real, its one prediction replaced by the one above (the same estimator settings)."""
    split, ckpt = scored
    out = tmp_path_factory.mktemp("calibrate-out")
    seen = []

    def same_prediction(estimator, dataset_dir, *args, **kwargs):
        seen.append((estimator.checkpoint.path, Path(dataset_dir), estimator.box_fit is not None))
        return split

    buf = io.StringIO()
    with pytest.MonkeyPatch.context() as mp, contextlib.redirect_stdout(buf):
        mp.setattr(calibrate_module, "predict_and_score", same_prediction)
        code = cli_main(["calibrate", str(lmo_dir), "--checkpoint", str(ckpt), "--precision", "0.5",
                         "--precision", "0.2", "--out", str(out / "cal.json"), "--plot", str(out / "cal.png"),
                         "--save"])
    assert code == 0 and seen == [(ckpt, lmo_dir, True)]
    return out, buf.getvalue(), ckpt


def test_the_written_calibration_is_the_one_saved_and_printed(calibrated, lmo_dir):
    out, printed, ckpt = calibrated
    written = CalibrationSet.from_json(json.loads((out / "cal.json").read_text()))
    assert load_checkpoint(ckpt).calibration == written
    assert written.precisions == (0.5, 0.2)
    cal = written.get(0.5)
    assert cal.dataset["name"] == lmo_dir.resolve().name and len(cal.dataset["sha256"]) == 64
    assert set(cal.objects) == {1, 5, 6, 8, 9, 10, 11, 12}
    assert sum(o.targets for o in cal.objects.values()) == cal.dataset["targets"]
    for obj_id in cal.objects:
        assert f"\n{obj_id:>5} " in printed
    assert (out / "cal.png").stat().st_size > 5000


def test_every_threshold_keeps_its_promise_on_the_poses_it_came_from(scored):
    split, _ = scored
    poses, targets = split_poses(split)
    cals = [calibrate(poses, targets, 0.5)]
    assert {o.targets for o in cals[0].objects.values()} and sum(targets.values()) == 285
    for obj_id, entry in cals[0].objects.items():
        mine = [(c, ok) for o, c, ok in poses if o == obj_id]
        if entry.threshold is None:
            assert all(wilson_lower_bound(sum(ok for c, ok in mine if c >= t), sum(c >= t for c, _ in mine)) < 0.5
                       for t, _ in mine)
            continue
        kept = [ok for c, ok in mine if c >= entry.threshold]
        assert (len(kept), sum(kept)) == (entry.accepted, entry.correct)
        assert wilson_lower_bound(sum(kept), len(kept)) >= 0.5
        lower = [c for c, _ in mine if c < entry.threshold]  # no lower threshold keeps the promise
        for t in lower:
            sel = [ok for c, ok in mine if c >= t]
            assert wilson_lower_bound(sum(sel), len(sel)) < 0.5


def test_evaluate_sets_the_stored_thresholds_against_the_poses(calibrated, scored):
    _, _, ckpt = calibrated
    split, _ = scored
    stored = load_checkpoint(ckpt).calibration
    check = calibration_check(stored, split)
    assert set(check) == {"0.5", "0.2"}
    _, targets = split_poses(split)
    for obj_id, entry in stored.get(0.5).objects.items():
        got = check["0.5"][str(obj_id)]
        # calibrated on these very poses: the check finds exactly what the calibration counted
        assert (got["accepted"], got["correct"], got["targets"]) == (entry.accepted, entry.correct, entry.targets)
        assert got["threshold"] == entry.threshold and got["promised"] == 0.5
    total = check["0.5"]["all"]
    assert total["accepted"] == sum(e.accepted for e in stored.get(0.5).objects.values())
    assert total["targets"] == sum(targets.values()) == 285
