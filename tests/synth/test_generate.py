"""generate_dataset end to end: BOP files, determinism across worker counts, models, targets, CLI."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from pvit6d.synth.bop_writer import OutputExistsError
from pvit6d.synth.generate import generate_dataset
from pvit6d.synth.mesh_loading import DuplicateObjectIdError

from .conftest import dataset_files

pytestmark = pytest.mark.render
IMAGES = 6
OPTIONS = {"images_per_scene": 4, "objects_per_image": (2, 4), "distractors_per_image": (1, 3)}


@pytest.fixture(scope="module")
def datasets(demo_models_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """The same test split rendered in one process and with two workers, plus another seed."""
    root = tmp_path_factory.mktemp("synth")
    out = {}
    for name, workers, seed in (("one", 1, 7), ("two", 2, 7), ("other_seed", 1, 8)):
        out[name] = generate_dataset(
            [demo_models_dir],
            root / name,
            images=IMAGES,
            split="test",
            seed=seed,
            workers=workers,
            progress=False,
            **OPTIONS,
        )
    return out


def test_same_seed_same_bytes_for_any_worker_count(datasets: dict[str, Path]) -> None:
    one, two = dataset_files(datasets["one"]), dataset_files(datasets["two"])
    assert sorted(one) == sorted(two)
    differing = [name for name in one if one[name] != two[name]]
    assert differing == []
    other = dataset_files(datasets["other_seed"])
    assert other["test/000000/scene_gt.json"] != one["test/000000/scene_gt.json"]


def test_bop_layout_and_json_round_trip(datasets: dict[str, Path]) -> None:
    root = datasets["one"]
    assert sorted(p.name for p in (root / "test").iterdir()) == ["000000", "000001"]  # 4 + 2 images
    camera = json.loads((root / "camera.json").read_text())
    assert camera["width"] == 640 and camera["height"] == 480 and camera["fx"] == pytest.approx(572.4114)
    seen = 0
    for scene in sorted((root / "test").iterdir()):
        gt = json.loads((scene / "scene_gt.json").read_text())
        info = json.loads((scene / "scene_gt_info.json").read_text())
        cams = json.loads((scene / "scene_camera.json").read_text())
        assert list(gt) == list(info) == list(cams)
        for im_id in gt:
            seen += 1
            image = cv2.imread(str(scene / "rgb" / f"{int(im_id):06d}.jpg"))
            assert image is not None and image.shape == (480, 640, 3)
            K = np.array(cams[im_id]["cam_K"]).reshape(3, 3)
            assert cams[im_id]["depth_scale"] == 1.0 and K[0, 0] == pytest.approx(572.4114)
            assert 2 <= len(gt[im_id]) <= 4 and len(gt[im_id]) == len(info[im_id])
            for g, i in zip(gt[im_id], info[im_id], strict=True):
                R = np.array(g["cam_R_m2c"]).reshape(3, 3)
                np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-9)
                assert 101 <= g["obj_id"] <= 105 and g["cam_t_m2c"][2] > 0
                assert i["px_count_visib"] <= i["px_count_valid"] <= i["px_count_all"]
                assert i["visib_fract"] == pytest.approx(i["px_count_visib"] / max(i["px_count_all"], 1))
                if i["px_count_visib"] > 0:
                    x, y, w, h = i["bbox_visib"]
                    assert x >= 0 and y >= 0 and x + w < 640 and y + h < 480
                    xo, yo, wo, ho = i["bbox_obj"]
                    assert xo <= x and yo <= y and xo + wo >= x + w and yo + ho >= y + h
                else:
                    assert i["bbox_visib"] == [-1, -1, -1, -1] == i["bbox_obj"]
    assert seen == IMAGES


def test_models_folder_is_copied(datasets: dict[str, Path], demo_models_dir: Path) -> None:
    models = datasets["one"] / "models"
    assert json.loads((models / "models_info.json").read_text()) == json.loads(
        (demo_models_dir / "models_info.json").read_text()
    )
    for ply in sorted(demo_models_dir.glob("obj_*.ply")):
        assert (models / ply.name).read_bytes() == ply.read_bytes()


def test_targets_list_the_visible_instances(datasets: dict[str, Path]) -> None:
    root = datasets["one"]
    targets = json.loads((root / "test_targets_bop19.json").read_text())
    expected: dict[tuple[int, int, int], int] = {}
    for scene in sorted((root / "test").iterdir()):
        gt = json.loads((scene / "scene_gt.json").read_text())
        info = json.loads((scene / "scene_gt_info.json").read_text())
        for im_id in gt:
            for g, i in zip(gt[im_id], info[im_id], strict=True):
                if i["visib_fract"] >= 0.1:
                    key = (int(scene.name), int(im_id), g["obj_id"])
                    expected[key] = expected.get(key, 0) + 1
    got = {(t["scene_id"], t["im_id"], t["obj_id"]): t["inst_count"] for t in targets}
    assert got == expected and len(got) > 0


def test_existing_split_is_refused_unless_overwritten(datasets: dict[str, Path], demo_models_dir: Path) -> None:
    with pytest.raises(OutputExistsError, match="already holds data"):
        generate_dataset([demo_models_dir], datasets["one"], images=1, split="test", workers=1, progress=False)


def test_duplicate_object_ids_across_folders_are_refused(demo_models_dir: Path, tmp_path: Path) -> None:
    with pytest.raises(DuplicateObjectIdError, match="101"):
        generate_dataset([demo_models_dir, demo_models_dir], tmp_path / "out", images=1, workers=1, progress=False)


def test_cli_renders_a_train_split_with_masks(demo_models_dir: Path, tmp_path: Path, capsys) -> None:
    from pvit6d.cli import main

    out = tmp_path / "cli"
    code = main(
        [
            "synth",
            str(demo_models_dir),
            str(out),
            "--images",
            "2",
            "--workers",
            "1",
            "--seed",
            "3",
            "--objects-per-image",
            "1",
            "2",
            "--masks",
            "--image-format",
            "png",
            "--quiet",
        ]
    )
    assert code == 0 and capsys.readouterr().out.strip() == str(out)
    scene = out / "train" / "000000"
    gt = json.loads((scene / "scene_gt.json").read_text())
    info = json.loads((scene / "scene_gt_info.json").read_text())
    assert sorted(gt) == ["0", "1"] and not (out / "test_targets_bop19.json").exists()
    mask = cv2.imread(str(scene / "mask_visib" / "000000_000000.png"), cv2.IMREAD_GRAYSCALE)
    assert int((mask > 0).sum()) == info["0"][0]["px_count_visib"]
    assert (scene / "rgb" / "000001.png").is_file()
    synth_info = json.loads((out / "synth_train.json").read_text())
    assert synth_info["seed"] == 3 and synth_info["obj_ids"] == [101, 102, 103, 104, 105]


def test_object_look_flags_change_the_pixels_but_not_the_scenes(demo_models_dir: Path, tmp_path: Path) -> None:
    """`--object-colour-jitter`, `--object-brightness`, `--metallic`, `--roughness` reach the renderer, and the
    same seed keeps every pose, box and visibility: a test set that differs from another only in the objects' look."""
    from pvit6d.cli import main

    look = ["--object-colour-jitter", "0.6", "--object-brightness", "0.4", "1.8", "--metallic", "0.5", "1.0",
            "--roughness", "0.05", "0.4"]
    out = {}
    for name, extra in (("default", []), ("look", look)):
        out[name] = tmp_path / name
        args = ["synth", str(demo_models_dir), str(out[name]), "--images", "2", "--workers", "1", "--seed", "5",
                "--split", "test", "--image-format", "png", "--quiet"]
        assert main(args + extra) == 0
    options = json.loads((out["look"] / "synth_test.json").read_text())["options"]
    assert options["object_colour_jitter"] == 0.6 and options["object_brightness"] == [0.4, 1.8]
    assert options["metallic"] == [0.5, 1.0] and options["roughness"] == [0.05, 0.4]
    scene = Path("test") / "000000"
    for name in ("scene_gt.json", "scene_gt_info.json", "scene_camera.json"):
        assert (out["default"] / scene / name).read_text() == (out["look"] / scene / name).read_text(), name
    targets = "test_targets_bop19.json"
    assert (out["default"] / targets).read_text() == (out["look"] / targets).read_text()
    a = cv2.imread(str(out["default"] / scene / "rgb" / "000000.png")).astype(np.int16)
    b = cv2.imread(str(out["look"] / scene / "rgb" / "000000.png")).astype(np.int16)
    changed = np.abs(a - b).max(axis=2)
    info = json.loads((out["default"] / scene / "scene_gt_info.json").read_text())["0"]
    in_boxes = np.zeros(changed.shape, bool)
    for inst in info:  # the visible boxes, grown by the reach of the blur (motion blur up to 7 px)
        x, y, w, h = inst["bbox_visib"]
        in_boxes[max(y - 8, 0):y + h + 8, max(x - 8, 0):x + w + 8] = True
    assert (changed > 10).sum() > 0.5 * sum(inst["px_count_visib"] for inst in info)  # the objects changed
    assert not changed[~in_boxes].any()  # and nothing else did


def test_object_look_out_of_range_is_refused(demo_models_dir: Path, tmp_path: Path, capsys) -> None:
    from pvit6d.cli import main

    code = main(["synth", str(demo_models_dir), str(tmp_path / "x"), "--images", "1", "--metallic", "0.2", "1.5",
                 "--quiet"])
    assert code != 0 and "metallic must lie in [0.0, 1.0], got 1.5" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()
