"""Oriented 3D boxes and their exact intersection-over-union (numpy, float64, batched).

An object's model-frame box is axis-aligned in the model frame (models_info.json: min_x, min_y,
min_z and size_x, size_y, size_z, mm). Under a pose (R, t) it becomes an oriented box in the camera
frame. The IoU of two such boxes is computed exactly, for a whole batch of pairs at once: the
boundary of A n B is the part of A's faces inside B plus the part of B's faces inside A, so each of
the 12 faces is clipped (as a convex polygon) by the 6 half-spaces of the other box, and the volume
follows from the divergence theorem, V = sum over the clipped faces of the signed tetrahedra they
span with a reference point. Faces of A and B in one plane with the same outward normal are counted
once (through A). Comparing axis-aligned boxes instead is wrong: a 90 degree
rotation error of a non-cubic box must give IoU < 1.
"""

from __future__ import annotations

import itertools
from typing import Any

import numpy as np

# Corner i has bits (bx, by, bz) with i = 4 bx + 2 by + bz: corner = box_min + box_size * bits.
_CORNER_BITS = np.array(list(itertools.product((0, 1), repeat=3)), dtype=np.float64)
# Each face of the box as a cycle of corner indices (orientation fixed later from the centroid).
_BOX_FACES = np.array(((0, 1, 3, 2), (4, 5, 7, 6), (0, 1, 5, 4), (2, 3, 7, 6), (0, 2, 6, 4), (1, 3, 7, 5)))
_EPS = 1e-9
# A quadrilateral clipped by 6 planes has at most 4 + 6 vertices; 2 spare slots for tolerance ties.
_MAX_VERTICES = 12


def box_corners(box_min: Any, box_size: Any) -> np.ndarray:
    """The 8 corners (8, 3) of the axis-aligned box [box_min, box_min + box_size], corner order above."""
    return _boxes_corners(np.reshape(box_min, (1, 3)), np.reshape(box_size, (1, 3)))[0]


def _boxes_corners(box_min: np.ndarray, box_size: np.ndarray) -> np.ndarray:
    """(N, 8, 3) corners of the boxes [box_min, box_min + box_size], each (N, 3) mm."""
    box_min, box_size = np.asarray(box_min, np.float64), np.asarray(box_size, np.float64)
    bad = np.any(box_size <= 0, axis=-1) | ~np.all(np.isfinite(box_size), axis=-1)
    if np.any(bad):
        raise ValueError(f"box size must be 3 positive finite numbers, got {box_size[np.argmax(bad)].tolist()}")
    return box_min[:, None] + _CORNER_BITS[None] * box_size[:, None]


def box_volume(corners: np.ndarray) -> float:
    """Volume of a box given by its 8 corners in `box_corners` order (any rotation and translation)."""
    return float(_box_volumes(np.asarray(corners, dtype=np.float64)[None])[0])


def _box_volumes(corners: np.ndarray) -> np.ndarray:
    """(N,) volumes of boxes given by their corners (N, 8, 3)."""
    e = np.stack((corners[:, 4] - corners[:, 0], corners[:, 2] - corners[:, 0], corners[:, 1] - corners[:, 0]), 1)
    return np.abs(np.linalg.det(e))


def _oriented_faces(corners: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Faces (N, 6, 4, 3) ordered counter-clockwise seen from outside, unit outward normals (N, 6, 3)
    and plane offsets (N, 6): a point x is inside face k's half-space when normal . x <= offset."""
    faces = corners[:, _BOX_FACES]  # (N, 6, 4, 3)
    n = np.cross(faces[:, :, 1] - faces[:, :, 0], faces[:, :, 2] - faces[:, :, 0])
    inward = np.einsum("nki,nki->nk", n, faces[:, :, 0] - corners.mean(1)[:, None]) < 0
    faces = np.where(inward[..., None, None], faces[:, :, ::-1], faces)
    n = np.where(inward[..., None], -n, n)
    n = n / np.linalg.norm(n, axis=-1, keepdims=True)
    return faces, n, np.einsum("nki,nki->nk", n, faces[:, :, 0])


def _clip_polygons(poly: np.ndarray, count: np.ndarray, normal: np.ndarray, offset: np.ndarray,
                   tol: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Keep the part of each convex polygon where normal . x - offset <= tol (Sutherland-Hodgman, batched).

    poly (K, W, 3) with the first count (K,) vertices valid; normal (K, 3); offset, tol (K,) mm.
    Returns the clipped polygons in the same layout (orientation kept; ties give repeated vertices,
    which span no area)."""
    K, W, _ = poly.shape
    dist = np.einsum("kwi,ki->kw", poly, normal) - offset[:, None]
    slot = np.arange(W)[None]
    valid = slot < count[:, None]
    nxt = (slot + 1) % np.maximum(count, 1)[:, None]
    q = np.take_along_axis(poly, nxt[..., None], axis=1)
    dq = np.take_along_axis(dist, nxt, axis=1)
    inside = dist <= tol[:, None]
    keep = valid & inside
    crossing = valid & (inside != np.take_along_axis(inside, nxt, axis=1))
    frac = np.clip(np.where(crossing, dist / np.where(crossing, dist - dq, 1.0), 0.0), 0.0, 1.0)
    x = poly + (q - poly) * frac[..., None]
    candidates = np.stack((poly, x), axis=2).reshape(K, 2 * W, 3)
    mask = np.stack((keep, crossing), axis=2).reshape(K, 2 * W)
    new_count = mask.sum(1)
    if np.any(new_count > W):
        raise RuntimeError(f"clipped polygon has {int(new_count.max())} vertices, more than the {W} a box allows")
    order = np.argsort(~mask, axis=1, kind="stable")[:, :W]
    return np.take_along_axis(candidates, order[..., None], axis=1), new_count


def box_intersection_volumes(corners_a: np.ndarray, corners_b: np.ndarray) -> np.ndarray:
    """(N,) exact volumes of the intersections of oriented boxes given by their corners (N, 8, 3)."""
    ca = np.asarray(corners_a, dtype=np.float64)
    cb = np.asarray(corners_b, dtype=np.float64)
    if ca.ndim != 3 or ca.shape[1:] != (8, 3) or cb.shape != ca.shape:
        raise ValueError(f"expected two corner arrays of shape (N, 8, 3), got {ca.shape} and {cb.shape}")
    N = ca.shape[0]
    faces_a, n_a, d_a = _oriented_faces(ca)
    faces_b, n_b, d_b = _oriented_faces(cb)
    eps = _EPS * np.maximum(1.0, np.maximum(np.abs(ca).max((1, 2)), np.abs(cb).max((1, 2))))  # (N,) mm
    # 12 polygons per pair: A's faces (clipped by B's planes), then B's faces (clipped by A's planes).
    poly = np.zeros((N, 12, _MAX_VERTICES, 3))
    poly[:, :, :4] = np.concatenate((faces_a, faces_b), axis=1)
    poly = poly.reshape(N * 12, _MAX_VERTICES, 3)
    count = np.full(N * 12, 4)
    # The 6 clipping planes of each polygon: those of the other box.
    normal = np.repeat(np.stack((n_b, n_a), 1), 6, axis=1)  # (N, 12, 6, 3)
    offset = np.repeat(np.stack((d_b, d_a), 1), 6, axis=1)  # (N, 12, 6)
    # Points within eps of a plane count as inside, except on a face of B against a plane of A facing
    # the same way: (nearly) coplanar faces with one outward normal are then counted once, through A,
    # while touching faces (opposite normals) keep both pieces, which cancel.
    same_way = np.einsum("nfi,nfki->nfk", np.concatenate((n_a, n_b), axis=1), normal) > 0
    from_b = (np.arange(12) >= 6)[None, :, None]
    tol = np.where(from_b & same_way, -eps[:, None, None], eps[:, None, None])  # (N, 12, 6)
    for k in range(6):
        poly, count = _clip_polygons(poly, count, normal[:, :, k].reshape(-1, 3), offset[:, :, k].reshape(-1),
                                     tol[:, :, k].reshape(-1))
    # Signed tetrahedra (v0, vk, vk+1, ref) of each polygon's fan, ref = centre of box A.
    v = poly.reshape(N, 12, _MAX_VERTICES, 3) - ca.mean(1)[:, None, None]
    count = count.reshape(N, 12)
    tet = np.einsum("nfi,nfki->nfk", v[:, :, 0], np.cross(v[:, :, 1:-1], v[:, :, 2:]))  # (N, 12, W - 2)
    in_fan = np.arange(2, _MAX_VERTICES)[None, None] < count[..., None]
    return np.maximum((tet * in_fan).sum((1, 2)) / 6.0, 0.0)


def oriented_box_ious(corners_a: np.ndarray, corners_b: np.ndarray) -> np.ndarray:
    """(N,) exact IoUs in [0, 1] of oriented boxes given by their corners (N, 8, 3), `box_corners` order."""
    inter = box_intersection_volumes(corners_a, corners_b)
    union = _box_volumes(np.asarray(corners_a, np.float64)) + _box_volumes(np.asarray(corners_b, np.float64)) - inter
    return np.clip(inter / union, 0.0, 1.0)


def oriented_box_iou(corners_a: np.ndarray, corners_b: np.ndarray) -> float:
    """Exact IoU in [0, 1] of two oriented boxes given by their corners (8, 3) in `box_corners` order."""
    return float(oriented_box_ious(np.asarray(corners_a)[None], np.asarray(corners_b)[None])[0])


def pose_box_ious(R_a: Any, t_a: Any, R_b: Any, t_b: Any, box_min: Any, box_size: Any) -> np.ndarray:
    """(N,) IoUs of object boxes placed by poses a and b: R (N, 3, 3), t (N, 3) mm, box_min and
    box_size (N, 3) or (3,) mm (models_info.json's min_* and size_*)."""
    R_a, R_b = np.asarray(R_a, np.float64), np.asarray(R_b, np.float64)
    N = R_a.shape[0]
    corners = _boxes_corners(np.broadcast_to(box_min, (N, 3)), np.broadcast_to(box_size, (N, 3)))
    ca = np.einsum("nij,nkj->nki", R_a, corners) + np.asarray(t_a, np.float64).reshape(N, 1, 3)
    cb = np.einsum("nij,nkj->nki", R_b, corners) + np.asarray(t_b, np.float64).reshape(N, 1, 3)
    return oriented_box_ious(ca, cb)


def pose_box_iou(R_a: Any, t_a: Any, R_b: Any, t_b: Any, box_min: Any, box_size: Any) -> float:
    """IoU of an object's model box placed by pose a and by pose b (R (3, 3), t (3,) mm)."""
    return float(pose_box_ious(np.reshape(R_a, (1, 3, 3)), np.reshape(t_a, (1, 3)), np.reshape(R_b, (1, 3, 3)),
                               np.reshape(t_b, (1, 3)), box_min, box_size)[0])
