import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from pvit6d.geometry.allocentric import egocentric_to_allocentric
from pvit6d.geometry.camera import project
from pvit6d.geometry.roi import roi_from_bbox, sizp_focal
from pvit6d.geometry.rotation import geodesic_angle, matrix_to_rotation_6d
from pvit6d.geometry.translation import Z_MODES, encode_translation
from pvit6d.models.decode import CropGeometry, decode_poses
from pvit6d.models.pvit6d import SCCA_VARIANTS, PViT6DConfig, create_model

K = np.array([[572.4, 0, 325.3], [0, 573.6, 242.0], [0, 0, 1.0]])


@pytest.mark.parametrize("scca", SCCA_VARIANTS)
def test_forward_shapes_and_gradients_reach_tokens(scca):
    torch.manual_seed(0)
    model = create_model("xxs", num_objects=5, scca=scca)
    images = torch.randn(3, 3, 128, 128)
    out = model(images, torch.tensor([0, 3, 3]))
    assert out.rot6d.shape == (3, 6) and out.gamma.shape == (3, 3) and out.conf_logits.shape == (3, 5)
    (out.rot6d.sum() + out.gamma.sum() + out.conf_logits.sum()).backward()
    for name in ("rot_embed", "trans_embed"):
        grad = getattr(model, name).weight.grad
        assert grad[3].abs().sum() > 0 and grad[0].abs().sum() > 0
        assert grad[1].abs().sum() == 0  # classes not in the batch get no gradient
    assert model.scit.grad.abs().sum() > 0


def test_the_amodal_head_gives_four_extensions_per_roi():
    torch.manual_seed(0)
    assert create_model("xxs", num_objects=2)(torch.randn(1, 3, 128, 128), torch.tensor([0])).amodal is None
    model = create_model("xxs", num_objects=2, amodal_head=True)
    out = model(torch.randn(3, 3, 128, 128), torch.tensor([0, 1, 1]))
    assert out.amodal.shape == (3, 4)
    out.amodal.sum().backward()
    assert model.trans_embed.weight.grad.abs().sum() > 0
    assert model.amodal_head[-1].weight.grad.abs().sum() > 0


def test_class_token_changes_the_prediction():
    torch.manual_seed(0)
    model = create_model("xxs", num_objects=4).eval()
    image = torch.randn(1, 3, 128, 128).expand(2, -1, -1, -1)
    out = model(image, torch.tensor([0, 2]))
    assert not torch.allclose(out.rot6d[0], out.rot6d[1])


def test_config_validation():
    with pytest.raises(ValueError, match="unknown backbone variant"):
        PViT6DConfig(variant="huge")
    with pytest.raises(ValueError, match="unknown SCCA"):
        PViT6DConfig(scca="attn-k")
    with pytest.raises(ValueError, match="unknown PViT-6D config keys"):
        PViT6DConfig.from_dict({"variant": "s", "colour": 1})
    with pytest.raises(TypeError, match="int64"):
        create_model("xxs", 2)(torch.zeros(1, 3, 128, 128), torch.tensor([0.0]))


@pytest.mark.parametrize("z_mode", Z_MODES)
@pytest.mark.parametrize("allocentric", [True, False])
def test_decode_inverts_the_training_targets(z_mode, allocentric):
    """Head outputs equal to the encoded targets decode back to the ground-truth pose."""
    rng = np.random.default_rng(1)
    B = 6
    R = Rotation.random(B, random_state=rng).as_matrix()
    t = np.stack([rng.uniform(-150, 150, B), rng.uniform(-100, 100, B), rng.uniform(400, 1400, B)], 1)
    c = project(t[:, None], K)[:, 0]
    bbox = np.concatenate([c - 40 + rng.normal(0, 5, (B, 2)), rng.uniform(50, 90, (B, 2))], 1)
    center, side = roi_from_bbox(bbox)
    focal = sizp_focal(K, bbox[:, 2:])
    diameter = rng.uniform(80, 250, B)
    Kb = np.broadcast_to(K, (B, 3, 3))
    gamma = encode_translation(t, Kb, center, side, focal, diameter, 224, z_mode)
    R_t = torch.tensor(R)
    R_code = egocentric_to_allocentric(R_t, torch.tensor(t)) if allocentric else R_t
    parts = (Kb, center, side, focal, diameter)
    geometry = CropGeometry(*(torch.tensor(np.asarray(x, dtype=np.float64)) for x in parts))
    R_dec, t_dec = decode_poses(matrix_to_rotation_6d(R_code), torch.tensor(gamma), geometry, 224, z_mode, allocentric)
    assert np.allclose(t_dec.numpy(), t, atol=1e-8)
    assert np.allclose(R_dec.numpy(), R, atol=1e-10)


def test_bf16_and_fp32_decoded_poses_agree():
    """The same random model in bf16 and fp32: rotation within 1 degree, translation within 1 % of depth."""
    torch.manual_seed(0)
    model = create_model("s", num_objects=3).eval()
    images = torch.randn(4, 3, 224, 224)
    obj = torch.tensor([0, 1, 2, 1])
    rng = np.random.default_rng(0)
    center = torch.tensor(rng.uniform(200, 400, (4, 2)))
    geometry = CropGeometry(torch.tensor(K).expand(4, 3, 3), center, torch.full((4,), 120.0, dtype=torch.float64),
                            torch.full((4,), 572.4, dtype=torch.float64), torch.full((4,), 150.0, dtype=torch.float64))
    with torch.inference_mode():
        out32 = model(images, obj)
        m16 = create_model("s", num_objects=3).eval()
        m16.load_state_dict(model.state_dict())
        m16 = m16.to(torch.bfloat16)
        out16 = m16(images.to(torch.bfloat16), obj)
    R32, t32 = decode_poses(out32.rot6d, out32.gamma, geometry, 224)
    R16, t16 = decode_poses(out16.rot6d.float(), out16.gamma.float(), geometry, 224)
    angle = torch.rad2deg(geodesic_angle(R32, R16))
    assert angle.max() < 1.0, angle
    rel = (t32 - t16).norm(dim=-1) / t32[:, 2]
    assert rel.max() < 0.01, rel
