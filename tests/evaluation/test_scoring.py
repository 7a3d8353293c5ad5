"""eval-results scoring: reproduces the BOP toolkit's LM-O figures and follows its matching rules."""

from __future__ import annotations

import argparse
import json
import math

import numpy as np
import pytest

from pvit6d.data.bop import load_scene, load_targets
from pvit6d.data.results import write_results_csv
from pvit6d.evaluation.scoring import (
    ScoringError,
    add_eval_results_arguments,
    greedy_match,
    main,
    run_eval_results,
    score_dataset,
    score_estimates,
    score_results,
)
from pvit6d.metrics import adds_error
from pvit6d.objects import ObjectRegistry
from tests.data.synthetic_bop import edit_json, write_dataset

# ../shared/data/lmo/README.md: reference scores of reference_results_dev.csv (BOP toolkit add/adi).
README_RECALL = {1: 42.86, 5: 47.50, 6: 38.24, 8: 65.00, 9: 37.14, 10: 29.41, 11: 62.96, 12: 22.50}
README_MEAN_RECALL, README_MEAN_AUC, README_N_TARGETS = 43.20, 67.58, 285


def _eval(argv):
    return run_eval_results(
        add_eval_results_arguments(argparse.ArgumentParser()).parse_args([str(a) for a in argv])
    )


def test_lmo_reference_results_reproduce_the_readme(lmo_dir, capsys):
    assert _eval([lmo_dir, lmo_dir / "reference_results_dev.csv", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert set(out) == {"n_targets", "mean_add_s_recall", "mean_auc_add_s", "per_object"}
    assert out["n_targets"] == README_N_TARGETS
    assert out["mean_add_s_recall"] == README_MEAN_RECALL
    assert out["mean_auc_add_s"] == README_MEAN_AUC
    assert {int(k): v["add_s_recall"] for k, v in out["per_object"].items()} == README_RECALL
    assert all(set(v) == {"add_s_recall", "auc_add_s"} for v in out["per_object"].values())
    # the human table carries the same figures
    assert _eval([lmo_dir, lmo_dir / "reference_results_dev.csv"]) == 0
    table = capsys.readouterr().out
    assert "43.20" in table and "67.58" in table and "ADD-S" in table


@pytest.fixture
def dataset(tmp_path):
    write_dataset(tmp_path, n_images=4, seed=1)
    targets = load_targets(tmp_path)
    scenes = {1: load_scene(tmp_path / "test", 1)}
    registry = ObjectRegistry.from_models_dir(tmp_path / "models", n_points=0)
    return tmp_path, targets, scenes, registry


def _gt_estimates(scenes, score=1.0, skip_obj=None):
    ests = []
    for scene_id, scene in scenes.items():
        for im_id, instances in scene.gt.items():
            for g in instances:
                if g.obj_id != skip_obj:
                    ests.append(
                        {
                            "scene_id": scene_id,
                            "im_id": im_id,
                            "obj_id": g.obj_id,
                            "score": score,
                            "R": g.R,
                            "t": g.t,
                        }
                    )
    return ests


def test_ground_truth_as_estimates_is_perfect_and_missing_is_failure(dataset):
    _, targets, scenes, registry = dataset
    report = score_estimates(_gt_estimates(scenes), targets, scenes, registry)
    assert report.n_targets == 8
    assert report.mean_add_s_recall == 100.0 and report.mean_auc_add_s == pytest.approx(100.0)
    assert all(r.success and r.error == pytest.approx(0.0, abs=1e-9) for r in report.targets)
    partial = score_estimates(_gt_estimates(scenes, skip_obj=2), targets, scenes, registry)
    assert partial.per_object[1].add_s_recall == 100.0
    assert partial.per_object[2].add_s_recall == 0.0 and partial.per_object[2].auc_add_s == 0.0
    assert partial.mean_add_s_recall == 50.0
    missing = [r for r in partial.targets if r.obj_id == 2]
    assert all(r.error == math.inf and r.est_index is None and not r.success for r in missing)
    assert score_estimates([], targets, scenes, registry).mean_auc_add_s == 0.0


def test_highest_scoring_estimate_is_the_one_scored(dataset):
    _, targets, scenes, registry = dataset
    good = _gt_estimates(scenes, score=0.5)
    bad = [{**e, "t": e["t"] + [0.0, 0.0, 50.0]} for e in good]
    high_bad = score_estimates(good + [{**b, "score": 0.9} for b in bad], targets, scenes, registry)
    assert high_bad.mean_add_s_recall == 0.0
    high_good = score_estimates([{**b, "score": 0.1} for b in bad] + good, targets, scenes, registry)
    assert high_good.mean_add_s_recall == 100.0
    # per-target results point at the estimate that was used
    assert all(r.score == 0.5 and r.est_index >= len(bad) for r in high_good.targets)


def test_adds_for_symmetric_objects_add_otherwise(dataset):
    _, targets, scenes, registry = dataset
    flip = np.diag([-1.0, -1.0, 1.0])  # object 2's symmetry (180 deg about z); object 1 has none
    ests = [{**e, "R": e["R"] @ flip} for e in _gt_estimates(scenes)]
    report = score_estimates(ests, targets, scenes, registry)
    assert registry[2].symmetric and not registry[1].symmetric
    assert report.per_object[2].add_s_recall == 100.0
    assert report.per_object[1].add_s_recall == 0.0


def test_error_threshold_is_strict_at_a_tenth_of_the_diameter(dataset):
    _, targets, scenes, registry = dataset
    d = registry[1].diameter
    for shift, success in ((0.1 * d * (1 - 1e-9), True), (0.1 * d * (1 + 1e-9), False)):
        ests = [{**e, "t": e["t"] + [shift, 0.0, 0.0]} for e in _gt_estimates(scenes) if e["obj_id"] == 1]
        report = score_estimates(ests, targets, scenes, registry)
        assert report.per_object[1].add_s_recall == (100.0 if success else 0.0)


def test_greedy_match_follows_score_order_and_threshold():
    errors = np.array([[8.0, 9.0], [2.0, 100.0]])  # rows: estimates by decreasing score
    assert greedy_match(errors, 5.0) == [-1, 0]  # the first is above the threshold: the second takes GT 0
    assert greedy_match(errors, 10.0) == [0, -1]  # the first takes its best GT; the second is left out
    assert greedy_match(np.array([[3.0, 3.0]]), 5.0) == [0]  # ties go to the lower GT index
    assert greedy_match(np.array([[5.0]]), 5.0) == [-1]
    assert greedy_match(np.array([[5.0]]), 5.0, inclusive=True) == [0]


def _toolkit_oracle(errors_by_target, diameter):
    """Per-threshold greedy matching, evaluated afresh at every threshold (the toolkit's procedure)."""

    def matched(errs, th, inclusive):
        taken, count = set(), 0
        for row in errs:
            cands = [
                (e, g) for g, e in enumerate(row) if g not in taken and (e <= th if inclusive else e < th)
            ]
            if cands:
                taken.add(min(cands)[1])
                count += 1
        return count

    n = sum(errs.shape[1] for errs in errors_by_target)
    recall = 100.0 * sum(matched(e, 0.1 * diameter, False) for e in errors_by_target) / n
    th = np.linspace(0, 100, 1001)
    acc = np.array([sum(matched(e, x, True) for e in errors_by_target) / n for x in th])
    return recall, float(np.trapezoid(acc, th))


def test_multi_instance_targets_match_the_toolkit_procedure(tmp_path):
    write_dataset(tmp_path, n_images=5, n_obj2=3, seed=4)
    targets = load_targets(tmp_path)
    scenes = {1: load_scene(tmp_path / "test", 1)}
    registry = ObjectRegistry.from_models_dir(tmp_path / "models", n_points=0)
    rng = np.random.default_rng(0)
    ests = []
    for e in _gt_estimates(scenes):
        if e["obj_id"] != 2:
            continue
        for _ in range(int(rng.integers(0, 3))):  # 0..2 noisy estimates per GT instance: some targets miss
            ests.append({**e, "score": float(rng.random()), "t": e["t"] + rng.normal(size=3) * 8.0})
    report = score_estimates(ests, targets, scenes, registry)

    obj = registry[2]
    errors_by_target = []
    for t in (t for t in targets if t.obj_id == 2):
        gts = [g for g in scenes[1].gt[t.im_id] if g.obj_id == 2]
        mine = sorted((e for e in ests if e["im_id"] == t.im_id), key=lambda e: -e["score"])[: t.inst_count]
        errs = np.array([[adds_error(e["R"], e["t"], g.R, g.t, obj.vertices) for g in gts] for e in mine])
        errors_by_target.append(errs.reshape(len(mine), len(gts)))
    recall, auc = _toolkit_oracle(errors_by_target, obj.diameter)
    assert 0.0 < recall < 100.0
    assert report.per_object[2].n_targets == 15
    assert report.per_object[2].add_s_recall == pytest.approx(recall, abs=1e-9)
    assert report.per_object[2].auc_add_s == pytest.approx(auc, abs=1e-9)
    # each estimate serves at most one GT instance
    used = [r.est_index for r in report.targets if r.est_index is not None]
    assert len(used) == len(set(used))


def test_in_memory_scoring_equals_csv_scoring(dataset):
    root, targets, scenes, registry = dataset
    rng = np.random.default_rng(3)
    ests = [
        {**e, "score": float(rng.random()), "t": e["t"] + rng.normal(size=3) * 5.0}
        for e in _gt_estimates(scenes)
    ]
    path = write_results_csv(root / "results.csv", ests)
    from_csv = score_results(root, path)
    in_memory = score_estimates(ests, targets, scenes, registry)
    assert from_csv.to_json() == in_memory.to_json() == score_dataset(root, ests).to_json()
    assert [r.error for r in from_csv.targets] == [r.error for r in in_memory.targets]
    for r in in_memory.targets:
        assert r.success == (r.error < r.threshold)


def test_malformed_csv_is_reported_with_line_and_field_and_not_scored(dataset, capsys):
    root, *_ = dataset
    path = root / "bad.csv"
    path.write_text(
        "scene_id,im_id,obj_id,score,R,t,time\n"
        "1,0,1,0.5,1 0 0 0 1 0 0 0 1,0 0 500,-1\n"
        "1,1,1,0.5,1 0 0 0 1 0 0 0 1,0 0 five,-1\n"
    )
    assert _eval([root, path, "--json"]) == 2
    captured = capsys.readouterr()
    assert captured.out == ""
    assert "line 3" in captured.err and "field 't'" in captured.err


def test_inconsistent_targets_and_missing_data(dataset, capsys):
    root, *_ = dataset
    edit_json(
        root / "test_targets_bop19.json",
        lambda d: [*d, {**d[0], "obj_id": 2, "im_id": 0, "inst_count": 1, "scene_id": 9}],
    )
    with pytest.raises(FileNotFoundError, match="000009"):
        score_results(root, write_results_csv(root / "r.csv", []))
    edit_json(root / "test_targets_bop19.json", lambda d: [{**d[0], "inst_count": 2}])
    with pytest.raises(ScoringError, match="expected 2 GT instance"):
        score_results(root, root / "r.csv")
    assert _eval([root, root / "r.csv"]) == 2
    assert "expected 2 GT instance" in capsys.readouterr().err
    assert _eval([root / "nowhere", root / "r.csv"]) == 2
    assert main([str(root / "nowhere"), str(root / "r.csv"), "--json"]) == 2
    assert "nowhere" in capsys.readouterr().err
