import numpy as np
import pytest
import torch

from pvit6d.geometry.camera import project
from pvit6d.geometry.roi import crop_affine, crop_image, roi_from_bbox
from pvit6d.inference import Detection, InvalidInputError, PoseEstimator
from pvit6d.models.checkpoint import save_checkpoint
from pvit6d.models.pvit6d import create_model
from pvit6d.objects import ObjectRegistry
from tests.data.synthetic_bop import write_models

K = [[600.0, 0, 320], [0, 600.0, 240], [0, 0, 1]]


@pytest.fixture(scope="module")
def estimator(tmp_path_factory):
    root = tmp_path_factory.mktemp("inference")
    write_models(root / "models")
    registry = ObjectRegistry.from_models_dir(root / "models")
    torch.manual_seed(0)
    save_checkpoint(root / "ckpt", create_model("xxs", len(registry)), registry.to_metadata())
    return PoseEstimator.from_checkpoint(root / "ckpt", device="cpu", precision="fp32")


@pytest.fixture(scope="module")
def image():
    return np.random.default_rng(0).integers(0, 255, (480, 640, 3), dtype=np.uint8)


def test_estimate_returns_one_pose_per_usable_detection_in_order(estimator, image):
    dets = [
        Detection(1, (100.0, 120.0, 60.0, 40.0), 0.9),
        Detection(7, (10.0, 10.0, 20.0, 20.0)),  # unknown object
        Detection(2, (700.0, 10.0, 20.0, 20.0)),  # outside the 640x480 image
        Detection(2, (300.0, 200.0, 50.0, 70.0)),
    ]
    poses, rejected = estimator.estimate(image, K, dets)
    assert [p.detection for p in poses] == [0, 3]
    assert [(r.detection, r.reason) for r in rejected] == [(1, "unknown_object"), (2, "box_outside_image")]
    for p in poses:
        assert p.R.shape == (3, 3) and p.t.shape == (3,) and p.quaternion.shape == (4,)
        assert np.allclose(p.R @ p.R.T, np.eye(3), atol=1e-6)
        assert 0.0 <= p.confidence <= 1.0
        assert p.confidence >= p.detected_confidence  # the refined class has the highest score
        assert p.obj_id in estimator.objects.ids
    assert poses[0].detected_obj_id == 1 and poses[1].detected_obj_id == 2


def test_batches_of_several_images_equal_one_by_one(estimator, image):
    other = np.ascontiguousarray(image[::-1])
    a, _ = estimator.prepare(image, K, [Detection(1, (100.0, 120.0, 60.0, 40.0))])
    b, _ = estimator.prepare(other, K, [Detection(2, (300.0, 200.0, 50.0, 70.0)), Detection(1, (5.0, 5.0, 90, 30))])
    together = estimator.predict(a + b)
    alone = estimator.predict(a) + estimator.predict(b)
    for x, y in zip(together, alone, strict=True):
        assert np.allclose(x.R, y.R, atol=1e-5) and np.allclose(x.t, y.t, rtol=1e-5)
        assert x.confidence == pytest.approx(y.confidence, abs=1e-5)


def test_crop_matches_the_geometry_convention(estimator, image):
    bbox = np.array([100.0, 120.0, 60.0, 40.0])
    rois, _ = estimator.prepare(image, K, [Detection(1, tuple(bbox))])
    center, side = roi_from_bbox(bbox)
    S = estimator.input_size
    ref = crop_image(image, crop_affine(center, side, S), S).astype(np.float32)
    mean = np.array(estimator.checkpoint.preprocessing.mean) * 255
    std = np.array(estimator.checkpoint.preprocessing.std) * 255
    assert rois[0].crops.shape == (1, 3, S, S)
    got = rois[0].crops[0].permute(1, 2, 0).numpy() * std + mean
    assert np.abs(got - ref).max() < 1e-3
    assert rois[0].sides == (pytest.approx(1.2 * 60),) and rois[0].focals == (600.0,)


@pytest.mark.parametrize(
    ("img", "cam", "dets", "code"),
    [
        (np.zeros((10, 10), np.uint8), K, [], "invalid_image"),
        (np.zeros((10, 10, 3), np.float32), K, [], "invalid_image"),
        (None, [[np.nan, 0, 1], [0, 1, 1], [0, 0, 1]], [], "invalid_intrinsics"),
        (None, [[0, 0, 0], [0, 0, 0], [0, 0, 1]], [], "invalid_intrinsics"),
        (None, K, [Detection(1, (10.0, 10.0, 0.0, 5.0))], "invalid_box"),
        (None, K, [Detection(1, (10.0, 10.0, -3.0, 5.0))], "invalid_box"),
    ],
)
def test_invalid_inputs_have_codes(estimator, image, img, cam, dets, code):
    with pytest.raises(InvalidInputError) as info:
        estimator.prepare(image if img is None else img, cam, dets)
    assert info.value.code == code


def test_model_info_and_warmup(estimator):
    info = estimator.model_info
    assert info["variant"] == "xxs" and info["obj_ids"] == [1, 2] and info["precision"] == "fp32"
    estimator.warmup((1, 3))


def test_warmup_runs_its_sizes_in_crops_and_every_other_view_count(estimator, monkeypatch):
    """At 3 default views, sizes 1 and 8 crops are one and three RoIs; then one RoI at 1, 5 and 9 views."""
    from pvit6d.geometry.crop_views import CropViews

    est = PoseEstimator(estimator.checkpoint, device="cpu", precision="fp32", views=CropViews(3))
    seen: list[tuple[int, ...]] = []
    predict = est.predict
    monkeypatch.setattr(est, "predict", lambda rois: seen.append(tuple(len(r.crops) for r in rois)) or predict(rois))
    est.warmup((1, 8))
    assert seen == [(3,), (3, 3, 3), (1,), (5,), (9,)]


def test_missing_default_model_says_so(monkeypatch, tmp_path):
    import pvit6d.inference as inference

    monkeypatch.setattr(inference, "DEFAULT_CHECKPOINT", tmp_path / "none")
    with pytest.raises(FileNotFoundError, match="no model yet"):
        PoseEstimator.from_checkpoint(None)


def _projected_size(estimator: PoseEstimator, pose) -> np.ndarray:
    """(2,) width, height px of the projected hull points of the pose's object."""
    uv = project(estimator.objects[pose.detected_obj_id].hull_points @ pose.R.T + pose.t, np.array(K))
    return uv.max(0) - uv.min(0)


def test_the_box_fit_moves_the_network_translation_onto_its_box(estimator, image):
    """Same checkpoint with and without the box fit: the fit keeps the allocentric rotation and the scores
    the network predicted; at full weight the projected object then just contains its box's size."""
    from pvit6d.geometry.allocentric import egocentric_to_allocentric
    from pvit6d.geometry.box_fit import BoxFit

    plain = PoseEstimator(estimator.checkpoint, device="cpu", precision="fp32", box_fit=None)
    full = PoseEstimator(estimator.checkpoint, device="cpu", precision="fp32",
                         box_fit=BoxFit(weight=1.0, aspect_tolerance=1e6))
    assert plain.model_info["box_fit"] is None and estimator.model_info["box_fit"]["weight"] == 0.7
    dets = [Detection(1, (100.0, 120.0, 60.0, 40.0)), Detection(2, (300.0, 200.0, 50.0, 70.0))]
    raw, _ = plain.estimate(image, K, dets)
    for fit in (estimator, full):
        fitted, _ = fit.estimate(image, K, dets)
        for f, r in zip(fitted, raw, strict=True):
            assert not np.allclose(f.t, r.t)
            allo = [egocentric_to_allocentric(torch.tensor(p.R), torch.tensor(p.t)).numpy() for p in (f, r)]
            assert np.allclose(allo[0], allo[1], atol=1e-9)
            assert (f.confidence, f.obj_id) == (r.confidence, r.obj_id)
    for f, r, d in zip(full.estimate(image, K, dets)[0], raw, dets, strict=True):
        ratio = _projected_size(full, f) / np.array(d.bbox[2:])
        before = _projected_size(plain, r) / np.array(d.bbox[2:])
        assert abs(before.min() - 1.0) > 0.1  # the random network's depth is off
        # (not exact: the rotation turns with the moved centre, and perspective)
        assert ratio.min() == pytest.approx(1.0, abs=0.05) and ratio.max() >= 0.95


def test_a_network_with_the_amodal_head_fits_its_poses_to_the_whole_boxes_it_predicts(tmp_path, image):
    """The head set to say "the object reaches half the box's width past its right side and a quarter of its
    height below": at full weight the projection fills that whole box, not the visible one."""
    from pvit6d.geometry.box_fit import BoxFit

    write_models(tmp_path / "models")
    registry = ObjectRegistry.from_models_dir(tmp_path / "models")
    torch.manual_seed(0)
    model = create_model("xxs", len(registry), amodal_head=True)
    with torch.no_grad():
        model.amodal_head[-1].weight.zero_()
        model.amodal_head[-1].bias.copy_(torch.tensor([0.0, 0.0, 0.5, 0.25]))
    save_checkpoint(tmp_path / "ckpt", model, registry.to_metadata())
    full = PoseEstimator.from_checkpoint(tmp_path / "ckpt", device="cpu", precision="fp32",
                                         box_fit=BoxFit(weight=1.0, aspect_tolerance=1e6))
    dets = [Detection(1, (100.0, 120.0, 60.0, 40.0)), Detection(2, (300.0, 200.0, 50.0, 70.0))]
    for views in (1, 3):
        for pose, d in zip(full.estimate(image, K, dets, views=views)[0], dets, strict=True):
            ratio = _projected_size(full, pose) / (np.array(d.bbox[2:]) * np.array([1.5, 1.25]))
            assert ratio.min() == pytest.approx(1.0, abs=0.05) and ratio.max() >= 0.95


def test_objects_saved_without_hull_points_are_left_as_the_network_put_them(tmp_path, image):
    write_models(tmp_path / "models")
    registry = ObjectRegistry.from_models_dir(tmp_path / "models")
    meta = registry.to_metadata()
    for m in meta:
        m.pop("hull_points")  # a checkpoint of an older format
    torch.manual_seed(0)
    save_checkpoint(tmp_path / "ckpt", create_model("xxs", len(registry)), meta)
    fit = PoseEstimator.from_checkpoint(tmp_path / "ckpt", device="cpu", precision="fp32")
    plain = PoseEstimator.from_checkpoint(tmp_path / "ckpt", device="cpu", precision="fp32", box_fit=None)
    assert fit.model_info["box_fit"]["objects_without_hull"] == [1, 2]
    dets = [Detection(1, (100.0, 120.0, 60.0, 40.0))]
    assert np.allclose(fit.estimate(image, K, dets)[0][0].t, plain.estimate(image, K, dets)[0][0].t)


def test_crop_views_crop_each_view_box_and_combine_them(estimator, image):
    """With 9 views each RoI holds the crops of view_boxes, turned by turn_crop_affine where they are
    (view 0: the box itself, as with one view); the pose is combine_view_poses of the views' own poses
    (each view predicted alone: the unturned ones through a one-view estimator on their boxes) and the
    scores are their mean."""
    import dataclasses

    from pvit6d.geometry.crop_views import CropViews, combine_view_poses, turn_crop_affine, view_boxes

    views = CropViews(9)
    multi = PoseEstimator(estimator.checkpoint, device="cpu", precision="fp32", box_fit=None, views=views)
    single = PoseEstimator(estimator.checkpoint, device="cpu", precision="fp32", box_fit=None)
    bbox = (300.0, 200.0, 50.0, 70.0)
    rois, _ = multi.prepare(image, K, [Detection(2, bbox)])
    (one,), _ = single.prepare(image, K, [Detection(2, bbox)])
    roi = rois[0]
    S = multi.input_size
    assert roi.crops.shape == (9, 3, S, S) and len(roi.sides) == len(roi.angles) == 9
    assert torch.equal(roi.crops[0], one.crops[0]) and roi.centers[0] == one.centers[0]
    boxes, turns = view_boxes(np.array(bbox), views)
    assert np.allclose(roi.angles, turns) and np.count_nonzero(turns) == 2
    turned = crop_image(image, turn_crop_affine(crop_affine(roi.centers[1], roi.sides[1], S), turns[1], S), S)
    mean = np.array(estimator.checkpoint.preprocessing.mean) * 255
    std = np.array(estimator.checkpoint.preprocessing.std) * 255
    assert np.abs(roi.crops[1].permute(1, 2, 0).numpy() * std + mean - turned).max() < 1e-3
    per_view = []
    for k, (box, turn) in enumerate(zip(boxes, turns, strict=True)):
        if turn:
            alone = dataclasses.replace(roi, crops=roi.crops[k:k + 1], centers=roi.centers[k:k + 1],
                                        sides=roi.sides[k:k + 1], focals=roi.focals[k:k + 1], angles=(turn,))
            per_view.append(multi.predict([alone])[0])
        else:
            per_view.append(single.estimate(image, K, [Detection(2, tuple(box))])[0][0])
    assert len({round(float(p.t[2]), 3) for p in per_view}) > 1  # the views do differ
    (combined,) = multi.predict(rois)
    sym = multi.objects[2]
    R_ref, t_ref = combine_view_poses(
        torch.from_numpy(np.stack([p.R for p in per_view]))[None].double(),
        torch.from_numpy(np.stack([p.t for p in per_view]))[None].double(),
        torch.tensor(np.asarray(sym.sym_R))[None], torch.tensor(np.asarray(sym.sym_t))[None])
    assert np.allclose(combined.R, R_ref[0].numpy(), atol=1e-5)
    assert np.allclose(combined.t, t_ref[0].numpy(), rtol=1e-5)
    assert combined.detected_confidence == pytest.approx(np.mean([p.detected_confidence for p in per_view]), abs=1e-5)
    assert multi.model_info["views"] == {"count": 9, "angle": 15.0, "scale": 0.1, "shift": 0.1}


def test_views_and_the_box_fit_may_differ_per_request_within_one_batch(estimator, image):
    """prepare(views=, box_fit=) overrides the estimator's defaults for its RoIs; RoIs with different view
    counts and fits batch together and give what each gives alone, and the same as an estimator made with
    those defaults; a view count that cannot be cropped is an invalid request."""
    from pvit6d.geometry.crop_views import CropViews

    a, _ = estimator.prepare(image, K, [Detection(1, (100.0, 120.0, 60.0, 40.0))], views=3, box_fit=False)
    b, _ = estimator.prepare(image[::-1].copy(), K, [Detection(2, (300.0, 200.0, 50.0, 70.0))])
    c, _ = estimator.prepare(image, K, [Detection(2, (20.0, 30.0, 90.0, 50.0))], views=9)
    assert [r.crops.shape[0] for r in a + b + c] == [3, 1, 9] and [r.box_fit for r in a + b + c] == [False, True, True]
    together = estimator.predict(a + b + c)
    alone = estimator.predict(a) + estimator.predict(b) + estimator.predict(c)
    for x, y in zip(together, alone, strict=True):
        assert np.allclose(x.R, y.R, atol=1e-5) and np.allclose(x.t, y.t, rtol=1e-5)
        assert np.allclose(x.R @ x.R.T, np.eye(3), atol=1e-6)
        assert x.confidence == pytest.approx(y.confidence, abs=1e-5)
    three_plain = PoseEstimator(estimator.checkpoint, device="cpu", precision="fp32", box_fit=None,
                                views=CropViews(3))
    (ref,), _ = three_plain.estimate(image, K, [Detection(1, (100.0, 120.0, 60.0, 40.0))])
    assert np.allclose(together[0].R, ref.R, atol=1e-5) and np.allclose(together[0].t, ref.t, rtol=1e-5)
    (fitted,), _ = three_plain.estimate(image, K, [Detection(1, (100.0, 120.0, 60.0, 40.0))], box_fit=True)
    assert not np.allclose(fitted.t, ref.t, rtol=1e-3)  # a request may turn the fit on, too
    with pytest.raises(InvalidInputError) as info:
        estimator.prepare(image, K, [Detection(1, (100.0, 120.0, 60.0, 40.0))], views=4)
    assert info.value.code == "invalid_views" and "one of (1, 3, 5, 9)" in str(info.value)
