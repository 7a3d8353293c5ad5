"""PoseLoss on real RoI samples of the LM-O slice: the confidence targets are the exact box IoUs."""

import numpy as np
import pytest
import torch
from torch.utils.data import default_collate

from pvit6d.data.dataset import RoiDataset, SampleConfig
from pvit6d.geometry.box3d import pose_box_iou
from pvit6d.geometry.rotation import matrix_to_rotation_6d, rotation_6d_to_matrix
from pvit6d.models.decode import CropGeometry, decode_poses
from pvit6d.models.pvit6d import PViT6DOutput
from pvit6d.objects import ObjectRegistry
from pvit6d.training.losses import LossConfig, PoseLoss

INPUT_SIZE = 64


@pytest.fixture(scope="module")
def loss_and_batch(lmo_dir):
    objects = ObjectRegistry.from_models_dir(lmo_dir / "models", n_points=200)
    config = SampleConfig(input_size=INPUT_SIZE, fp_wrong_class=0.25, fp_background=0.15)
    data = RoiDataset([lmo_dir / "test"], objects, config, seed=4)
    batch = default_collate([data[i] for i in range(0, len(data), max(1, len(data) // 40))][:40])
    assert 0 < int(batch["positive"].sum()) < len(batch["positive"]), "want positives and negatives"
    # LM-O's GT rotations are stored rounded (det up to 1.014): orthonormalise them, R and R_target
    # alike (Gram-Schmidt commutes with the rotation between them), so a perfect prediction exists.
    for key in ("R", "R_target"):
        batch[key] = rotation_6d_to_matrix(matrix_to_rotation_6d(batch[key]))
    return PoseLoss(objects, LossConfig(n_points=64)), batch


def _output(rot6d: torch.Tensor, gamma: torch.Tensor, n_classes: int) -> PViT6DOutput:
    return PViT6DOutput(rot6d=rot6d, gamma=gamma, conf_logits=torch.zeros(len(rot6d), n_classes))


def test_a_perfect_prediction_gets_iou_one_and_negatives_zero(loss_and_batch):
    loss, batch = loss_and_batch
    out = _output(matrix_to_rotation_6d(batch["R_target"]), batch["gamma"].clone(), len(loss.objects))
    _, parts, extra = loss(out, batch, INPUT_SIZE, "sizp", True)
    pos = batch["positive"]
    assert parts["rot"] < 1e-5 and parts["centroid"] < 1e-5 and parts["z"] < 1e-5
    np.testing.assert_allclose(extra["iou"][pos].numpy(), 1.0, atol=1e-4)
    assert torch.all(extra["iou"][~pos] == 0)
    cls = batch["target_index"].clamp_min(0)
    target = extra["conf_target"]
    assert torch.allclose(target[pos, cls[pos]], extra["iou"][pos].float())
    assert torch.count_nonzero(target) == int(pos.sum())


def test_confidence_targets_are_the_pairwise_iou_against_the_chosen_symmetric_copy(loss_and_batch):
    loss, batch = loss_and_batch
    g = torch.Generator().manual_seed(0)
    rot6d = matrix_to_rotation_6d(batch["R_target"]) + 0.3 * torch.randn(len(batch["R"]), 6, generator=g)
    gamma = batch["gamma"] + torch.tensor([0.05, 0.05, 0.1]) * torch.randn(len(batch["R"]), 3, generator=g)
    _, _, extra = loss(_output(rot6d, gamma, len(loss.objects)), batch, INPUT_SIZE, "sizp", True)
    best_sym = loss.rotation_errors(rotation_6d_to_matrix(rot6d), batch["R_target"],
                                    batch["target_index"].clamp_min(0)).argmin(1)
    geometry = CropGeometry(batch["cam_K"], batch["center"], batch["side"], batch["focal"], batch["diameter"])
    R_pred, t_pred = decode_poses(rot6d, gamma, geometry, INPUT_SIZE, "sizp", True)
    checked = 0
    for b in torch.nonzero(batch["positive"]).flatten().tolist():
        c, s = int(batch["target_index"][b]), int(best_sym[b])
        obj = loss.objects[loss.objects.obj_id(c)]
        R_gt, t_gt = batch["R"][b].double().numpy(), batch["t"][b].double().numpy()
        want = pose_box_iou(R_pred[b].numpy(), t_pred[b].numpy(), R_gt @ loss.sym_R[c, s].double().numpy(),
                            t_gt + R_gt @ loss._sym_t[c, s], obj.box_min, obj.extent)
        assert float(extra["iou"][b]) == pytest.approx(want, abs=1e-9)
        checked += 1
    assert checked > 5
    assert 0.0 < float(extra["iou"][batch["positive"]].mean()) < 0.99


def test_the_depth_loss_weighs_hidden_objects_by_their_hidden_fraction(loss_and_batch):
    """z_hidden_weight w: the depth term is the mean of |gamma_z error| weighted by 1 + w (1 - visib_fract) over
    the positives; w = 0 is the plain mean; the other terms do not change."""
    plain, batch = loss_and_batch
    g = torch.Generator().manual_seed(1)
    gamma = batch["gamma"] + 0.1 * torch.randn(len(batch["R"]), 3, generator=g)
    out = _output(matrix_to_rotation_6d(batch["R_target"]), gamma, len(plain.objects))
    weighted = PoseLoss(plain.objects, LossConfig(n_points=64, z_hidden_weight=3.0))
    pos = batch["positive"]
    v = batch["visib_fract"].double()
    assert v[pos].min() < 0.9, "want partly hidden positives"
    err = (gamma[:, 2] - batch["gamma"][:, 2]).abs().double()
    _, p0, _ = plain(out, batch, INPUT_SIZE, "sizp", True)
    _, p3, _ = weighted(out, batch, INPUT_SIZE, "sizp", True)
    assert p0["z"] == pytest.approx(float(err[pos].mean()), rel=1e-5)
    w = 1.0 + 3.0 * (1.0 - v[pos])
    assert p3["z"] == pytest.approx(float((w * err[pos]).sum() / w.sum()), rel=1e-5)
    assert p3["z"] != pytest.approx(p0["z"], rel=1e-3)
    assert p3["rot"] == p0["rot"] and p3["centroid"] == p0["centroid"]
    with pytest.raises(ValueError, match="z_hidden_weight must be >= 0"):
        LossConfig(z_hidden_weight=-1.0)


def test_the_depth_loss_can_divide_its_weighted_sum_by_the_number_of_positives(loss_and_batch):
    """z_norm = "positives": the weighted sum over the count of positives, so the objects in view keep the weight
    they have in the plain mean and the hidden ones gain; with w = 0 both norms are the plain mean."""
    plain, batch = loss_and_batch
    g = torch.Generator().manual_seed(2)
    gamma = batch["gamma"] + 0.1 * torch.randn(len(batch["R"]), 3, generator=g)
    out = _output(matrix_to_rotation_6d(batch["R_target"]), gamma, len(plain.objects))
    by_count = PoseLoss(plain.objects, LossConfig(n_points=64, z_hidden_weight=3.0, z_norm="positives"))
    by_count0 = PoseLoss(plain.objects, LossConfig(n_points=64, z_norm="positives"))
    pos = batch["positive"]
    err = (gamma[:, 2] - batch["gamma"][:, 2]).abs().double()[pos]
    w = 1.0 + 3.0 * (1.0 - batch["visib_fract"].double()[pos])
    _, p0, _ = plain(out, batch, INPUT_SIZE, "sizp", True)
    _, pc, _ = by_count(out, batch, INPUT_SIZE, "sizp", True)
    _, pc0, _ = by_count0(out, batch, INPUT_SIZE, "sizp", True)
    assert pc["z"] == pytest.approx(float((w * err).sum() / len(err)), rel=1e-5)
    assert pc["z"] > p0["z"]
    assert pc0["z"] == pytest.approx(p0["z"], rel=1e-6)
    with pytest.raises(ValueError, match="z_norm must be 'weights' or 'positives'"):
        LossConfig(z_norm="mean")


def test_the_amodal_term_is_the_l1_error_of_the_extensions_over_positives(loss_and_batch, lmo_dir):
    loss, batch = loss_and_batch
    pos = batch["positive"]
    base = _output(matrix_to_rotation_6d(batch["R_target"]), batch["gamma"].clone(), len(loss.objects))
    total, parts, _ = loss(base, batch, INPUT_SIZE, "sizp", True)
    assert "amodal" not in parts  # a network without the head
    amodal = batch["amodal"] + 0.1  # 0.1 off on each side of every sample
    amodal[~pos] = 5.0  # negatives carry no amodal loss
    total_a, parts_a, _ = loss(base._replace(amodal=amodal), batch, INPUT_SIZE, "sizp", True)
    assert parts_a["amodal"] == pytest.approx(0.4, abs=1e-5)
    assert float(total_a - total) == pytest.approx(0.4, abs=1e-5)
    l2 = PoseLoss(loss.objects, LossConfig(n_points=64, amodal_loss="l2", w_amodal=2.0))
    total_2, parts_2, _ = l2(base._replace(amodal=amodal), batch, INPUT_SIZE, "sizp", True)
    assert parts_2["amodal"] == pytest.approx(0.04, abs=1e-6)  # four sides, 0.1 ** 2 each
    assert float(total_2 - total) == pytest.approx(0.08, abs=1e-5)
    with pytest.raises(ValueError, match="amodal_loss"):
        LossConfig(amodal_loss="huber")


def test_the_amodal_targets_are_the_whole_box_past_the_visible_one(lmo_dir):
    """Without augmentation, every sample's target is amodal_extension of its GT boxes; some LM-O instances are
    hidden in part, so some targets are positive, and none are for the fully visible ones."""
    from pvit6d.data.dataset import amodal_extension

    objects = ObjectRegistry.from_models_dir(lmo_dir / "models", n_points=10)
    data = RoiDataset([lmo_dir / "test"], objects, SampleConfig(input_size=INPUT_SIZE, augment=False), seed=0)
    seen = 0
    for i in range(0, len(data), 7):
        inst = data.instances[i]
        info = data.scenes[(inst.split, inst.scene_id)].gt_info[inst.im_id][inst.gt_index]
        sample = data[i]
        expected = amodal_extension(np.asarray(info.bbox_visib), np.asarray(info.bbox_obj), 640, 480)
        np.testing.assert_allclose(sample["amodal"].numpy(), expected, atol=1e-6)
        seen += expected.max() > 0.05
        if info.visib_fract > 0.99:
            assert expected.max() < 0.05
    assert seen > 3


def test_amodal_extension_reads_the_boxes_and_cuts_the_whole_box_to_the_image():
    from pvit6d.data.dataset import AMODAL_MAX, amodal_extension

    # visible 40 x 20 at (100, 50); whole box 10 px more on the left, 20 below
    np.testing.assert_allclose(amodal_extension(np.array([100, 50, 40, 20]), np.array([90, 50, 50, 40]), 640, 480),
                               [0.25, 0.0, 0.0, 1.0])
    # a whole box past the image's left border counts only to the border
    np.testing.assert_allclose(amodal_extension(np.array([10, 50, 40, 20]), np.array([-30, 50, 80, 20]), 640, 480),
                               [0.25, 0.0, 0.0, 0.0])
    assert amodal_extension(np.array([100, 50, 4, 4]), np.array([0, 0, 640, 480]), 640, 480).max() == AMODAL_MAX
    assert not amodal_extension(np.array([-1, -1, -1, -1]), np.array([-1, -1, -1, -1]), 640, 480).any()


def test_the_amodal_head_trains_at_its_own_lr_only_where_its_scale_is_not_one():
    from pvit6d.models.pvit6d import create_model
    from pvit6d.training.train import param_groups

    model = create_model("xxs", num_objects=2, amodal_head=True)
    head = {id(p) for p in model.amodal_head.parameters()}
    same = param_groups(model, 1e-4, 1e-3)
    assert len(same) == len(param_groups(create_model("xxs", num_objects=2), 1e-4, 1e-3))  # no groups of its own
    scaled = param_groups(model, 1e-4, 1e-3, amodal_lr_scale=4.0)
    lrs = {id(p): g["lr"] for g in scaled for p in g["params"]}
    assert lrs.keys() == {id(p) for p in model.parameters()}
    assert all(lrs[i] == pytest.approx(4e-3) for i in head)
    assert all(lr == pytest.approx(1e-3) for i, lr in lrs.items() if i not in head)
    assert [g["lr"] for g in scaled[:len(same)]] == [g["lr"] for g in same]  # the others keep their places
