"""PViT-6D training losses (torch).

Pose (positive samples only, DESIGN.md section 4):
  rotation  L_R = min_{S in sym(obj)} avg_x |R_hat x - R S x|_1 over model points x, in units of the
            object diameter (so objects of any size weigh alike); R, R_hat allocentric.
  centroid  L1 on (gamma_x, gamma_y);   depth  L1 on gamma_z, a weighted mean: a sample weighs
            1 + z_hidden_weight * (1 - visib_fract), so that partly hidden objects, whose depth the
            visible box tells least about, count more (0: the plain mean). The weighted sum is divided
            by the weights' sum (z_norm = "weights": the hidden objects take weight from those in view)
            or by the number of positives (z_norm = "positives": those in view keep theirs).
Amodal box (positive samples, networks with the amodal head only): L1 (or, amodal_loss "l2", squared
error) on the four extensions of the visible box to the object's whole box (data/dataset.py,
amodal_extension), summed over the sides, weighted by w_amodal.
Confidence (all samples): the target of class i is GT-Score_i = c_scale(IoU_3D(GT, prediction)) for
the true class of a positive sample and 0 otherwise (other classes, wrong-class and background
false positives). The paper writes the loss as -sum_i GT_i log s_i; alone, that term is minimised by
s_i = 1 whatever the IoU, so, as usual for soft targets, the complementary term -(1 - GT_i) log(1 - s_i)
is added: a per-class binary cross-entropy on sigmoid scores. The 3D IoU is exact (oriented boxes),
against the symmetric GT pose closest to the prediction.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from pvit6d.geometry.box3d import pose_box_ious
from pvit6d.geometry.rotation import rotation_6d_to_matrix
from pvit6d.geometry.symmetry import symmetry_transforms
from pvit6d.models.decode import CropGeometry, decode_poses
from pvit6d.models.pvit6d import PViT6DOutput
from pvit6d.objects import ObjectRegistry

# Continuous symmetries are discretised more coarsely for the loss than for evaluation.
LOSS_SYM_STEP = 0.05


@dataclass(frozen=True)
class LossConfig:
    w_rot: float = 1.0
    w_centroid: float = 1.0
    w_z: float = 1.0
    w_conf: float = 1.0
    w_amodal: float = 1.0
    amodal_loss: str = "l1"  # "l1" (the median extension where the crop leaves it open) or "l2" (the mean)
    n_points: int = 500
    conf_iou_power: float = 1.0  # c_scale(IoU) = IoU ** power
    z_hidden_weight: float = 0.0  # extra depth-loss weight of a sample per hidden fraction (1 - visib_fract)
    z_norm: str = "weights"  # the weighted depth sum over: "weights" (their sum) or "positives" (their number)

    def __post_init__(self) -> None:
        if not self.z_hidden_weight >= 0.0:
            raise ValueError(f"loss z_hidden_weight must be >= 0, got {self.z_hidden_weight}")
        if self.amodal_loss not in ("l1", "l2"):
            raise ValueError(f"loss amodal_loss must be 'l1' or 'l2', got {self.amodal_loss!r}")
        if self.z_norm not in ("weights", "positives"):
            raise ValueError(f"loss z_norm must be 'weights' or 'positives', got {self.z_norm!r}")


class PoseLoss(nn.Module):
    """Holds per-class model points (in diameters) and symmetry rotations as buffers."""

    def __init__(self, objects: ObjectRegistry, config: LossConfig = LossConfig()) -> None:
        super().__init__()
        self.config = config
        self.objects = objects
        points, sym_R, sym_t = [], [], []
        for obj in objects:
            if obj.points is None:
                raise ValueError(f"object {obj.obj_id} has no sampled points; load the registry from its models folder")
            idx = np.linspace(0, len(obj.points) - 1, min(config.n_points, len(obj.points))).astype(int)
            p = np.asarray(obj.points, np.float64)[idx] / obj.diameter
            points.append(np.resize(p, (config.n_points, 3)))
            R_s, t_s = symmetry_transforms(obj.model_info(), max_sym_disc_step=LOSS_SYM_STEP)
            sym_R.append(R_s)
            sym_t.append(t_s)
        s_max = max(len(s) for s in sym_R)
        # Pad every class to s_max copies with its identity (BOP lists the identity first).
        sym = np.stack([np.concatenate([s, np.repeat(s[:1], s_max - len(s), 0)]) for s in sym_R])
        self._sym_t = np.stack([np.concatenate([t, np.zeros((s_max - len(t), 3))]) for t in sym_t])  # (C, S, 3) mm
        self._box_min = np.stack([obj.box_min for obj in objects])  # (C, 3) mm
        self._box_size = np.stack([obj.extent for obj in objects])  # (C, 3) mm
        self.register_buffer("points", torch.tensor(np.stack(points), dtype=torch.float32))  # (C, P, 3)
        self.register_buffer("sym_R", torch.tensor(sym, dtype=torch.float32))  # (C, S, 3, 3)

    def rotation_errors(self, R_hat: torch.Tensor, R_target: torch.Tensor, cls: torch.Tensor) -> torch.Tensor:
        """(B, S) mean L1 point distance (diameters) of R_hat to each symmetric copy R_target S."""
        M = R_hat[:, None] - R_target[:, None] @ self.sym_R[cls]  # (B, S, 3, 3)
        pts = self.points[cls]  # (B, P, 3)
        diff = torch.einsum("bsij,bpj->bspi", M, pts)
        return diff.abs().sum(-1).mean(-1)

    def forward(self, out: PViT6DOutput, batch: dict[str, Any], input_size: int, z_mode: str,
                allocentric: bool) -> tuple[torch.Tensor, dict[str, float], dict[str, Any]]:
        """Total loss, its parts (floats, for logging) and by-products (IoU, predicted poses)."""
        cfg = self.config
        positive = batch["positive"]
        target = batch["target_index"]
        cls = target.clamp_min(0)
        rot6d, gamma, logits = out.rot6d.float(), out.gamma.float(), out.conf_logits.float()
        n_pos = positive.sum().clamp_min(1)

        R_hat = rotation_6d_to_matrix(rot6d)
        rot_err = self.rotation_errors(R_hat, batch["R_target"], cls)  # (B, S)
        rot_min, best_sym = rot_err.min(dim=1)
        pos = positive.float()
        l_rot = (rot_min * pos).sum() / n_pos
        l_centroid = ((gamma[:, :2] - batch["gamma"][:, :2]).abs().sum(-1) * pos).sum() / n_pos
        w_z = pos * (1.0 + cfg.z_hidden_weight * (1.0 - batch["visib_fract"].float().clamp(0.0, 1.0)))
        z_denominator = w_z.sum().clamp_min(1.0) if cfg.z_norm == "weights" else n_pos
        l_z = ((gamma[:, 2] - batch["gamma"][:, 2]).abs() * w_z).sum() / z_denominator

        iou = self.box_ious(rot6d.detach(), gamma.detach(), batch, best_sym, input_size, z_mode, allocentric)
        conf_target = torch.zeros_like(logits)
        rows = torch.nonzero(positive).flatten()
        conf_target[rows, cls[rows]] = iou[rows].to(logits.dtype) ** cfg.conf_iou_power
        l_conf = F.binary_cross_entropy_with_logits(logits, conf_target, reduction="sum") / logits.shape[0]

        total = cfg.w_rot * l_rot + cfg.w_centroid * l_centroid + cfg.w_z * l_z + cfg.w_conf * l_conf
        named = [("rot", l_rot), ("centroid", l_centroid), ("z", l_z), ("conf", l_conf)]
        if out.amodal is not None:
            err = out.amodal.float() - batch["amodal"]
            err = err.abs() if cfg.amodal_loss == "l1" else err.square()
            l_amodal = (err.sum(-1) * pos).sum() / n_pos
            total = total + cfg.w_amodal * l_amodal
            named.append(("amodal", l_amodal))
        parts = {k: float(v.detach()) for k, v in [("loss", total), *named]}
        return total, parts, {"iou": iou, "conf_target": conf_target}

    @torch.no_grad()
    def box_ious(self, rot6d: torch.Tensor, gamma: torch.Tensor, batch: dict[str, Any], best_sym: torch.Tensor,
                 input_size: int, z_mode: str, allocentric: bool) -> torch.Tensor:
        """(B,) exact 3D IoU of the predicted pose vs the closest symmetric GT pose; 0 for negatives."""
        geometry = CropGeometry(batch["cam_K"], batch["center"], batch["side"], batch["focal"], batch["diameter"])
        R_pred, t_pred = decode_poses(rot6d.cpu(), gamma.cpu(), CropGeometry(*(g.cpu() for g in geometry)),
                                      input_size, z_mode, allocentric)
        ious = torch.zeros(rot6d.shape[0], dtype=torch.float64)
        rows = torch.nonzero(batch["positive"].cpu()).flatten()
        if len(rows) == 0:
            return ious
        cls = batch["target_index"].cpu()[rows].tolist()
        sym = best_sym.cpu()[rows].tolist()
        R_gt, t_gt = batch["R"].cpu().double()[rows].numpy(), batch["t"].cpu().double()[rows].numpy()
        sym_R = self.sym_R.cpu().double().numpy()[cls, sym]  # (P, 3, 3)
        sym_t = self._sym_t[cls, sym]  # (P, 3) mm
        ious[rows] = torch.from_numpy(pose_box_ious(
            R_pred[rows].numpy(), t_pred[rows].numpy(),
            R_gt @ sym_R, t_gt + np.einsum("pij,pj->pi", R_gt, sym_t),
            self._box_min[cls], self._box_size[cls]))
        return ious
