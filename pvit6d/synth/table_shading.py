"""The support plane of a table-top scene, shaded in numpy: texture, lights and the objects' shadows.

A plane needs no rasteriser. Each pixel's ray meets it at a known point; the texture is looked up
there (with a small mip pyramid against aliasing at grazing angles) and lit with the diffuse part
of pyrender's shading model, so that the plane matches the objects drawn by OpenGL: linear albedo
a = srgb_to_linear(texture) * colour_factor, colour = a * ambient + sum over lights of
(1 - 0.04) a / pi * max(n . l, 0) * radiance (directional: colour * intensity; point and spot:
divided by distance^2, spot lights also faded over their cone), displayed as colour^(1/2.2).
Shadows are the planar projections of the casters' convex hulls along each light (directional,
point and spot lights alike), softened by a pixel. Shading the plane this way costs a few
milliseconds where OpenGL on a CPU rasteriser spent a third of a second per image with shadow maps.

Frames: OpenCV camera frame, mm; the plane is given by `TablePlacement` (its z axis the normal).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import cv2
import numpy as np

from pvit6d.synth.camera_setup import CameraIntrinsics
from pvit6d.synth.scene_sampling import TABLE_TILES, Light, TablePlacement

SPOT_INNER_CONE, SPOT_OUTER_CONE = 0.25, 0.6  # radians, as the renderer's spot lights
DIFFUSE = (1.0 - 0.04) / math.pi  # pyrender's diffuse factor for a dielectric (f0 = 0.04)
SHADOW_SOFTNESS_PX = 1.0  # Gaussian sigma of the shadow edges
MIP_LEVELS = 5
MIN_SHADOW_DEPTH_MM = 10.0  # shadow points nearer the camera plane than this are dropped


def srgb_to_linear(c: np.ndarray) -> np.ndarray:
    """sRGB values in [0, 1] -> linear (pyrender's shader applies the inverse 1/2.2 gamma)."""
    c = np.asarray(c, dtype=np.float64)
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


def plane_points(camera: CameraIntrinsics, table: TablePlacement) -> tuple[np.ndarray, np.ndarray]:
    """Where each pixel's ray meets the plane: points (H, W, 3) mm in the camera frame, and the
    mask (H, W) of pixels whose ray meets the plane's square in front of the camera."""
    v, u = np.mgrid[0 : camera.height, 0 : camera.width].astype(np.float32)
    rays = np.stack([(u - camera.cx) / camera.fx, (v - camera.cy) / camera.fy, np.ones_like(u)], axis=-1)
    normal = np.asarray(table.R[:, 2], dtype=np.float32)
    origin = np.asarray(table.t, dtype=np.float32)
    denom = rays @ normal
    with np.errstate(divide="ignore", invalid="ignore"):
        s = np.where(np.abs(denom) > 1e-9, (normal @ origin) / denom, -1.0).astype(np.float32)
    points = rays * s[..., None]
    local = (points - origin) @ np.asarray(table.R, dtype=np.float32)  # table-frame coordinates
    half = table.size_mm / 2
    mask = (s > 0) & (np.abs(local[..., 0]) <= half) & (np.abs(local[..., 1]) <= half)
    return points, mask


def _texture_lookup(texture: np.ndarray, table: TablePlacement, points: np.ndarray) -> np.ndarray:
    """Linear albedo (H, W, 3) float32 of the plane at `points`: the texture repeated TABLE_TILES
    times per side, sampled from the mip level whose texels match the pixel footprint."""
    local = (points - np.asarray(table.t, np.float32)) @ np.asarray(table.R, np.float32)
    tile = table.size_mm / TABLE_TILES
    size = texture.shape[0]
    x = (local[..., 0] / tile + 0.5) * size
    y = (local[..., 1] / tile + 0.5) * size
    footprint = np.maximum(np.hypot(*np.gradient(x)), np.hypot(*np.gradient(y)))
    level = np.clip(np.round(np.log2(np.maximum(footprint, 1e-6))), 0, MIP_LEVELS - 1).astype(np.int32)
    out = np.zeros((*x.shape, 3), np.float32)
    image = texture.astype(np.float32)
    for k in range(MIP_LEVELS):
        chosen = level == k
        if chosen.any():
            scale = 2.0**k
            mx = np.mod(x / scale, image.shape[1]).astype(np.float32)
            my = np.mod(y / scale, image.shape[0]).astype(np.float32)
            out[chosen] = cv2.remap(image, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)[chosen]
        image = cv2.pyrDown(image)
    albedo = srgb_to_linear(out / 255.0).astype(np.float32)
    return albedo * np.asarray(table.colour_factor, np.float32)


def shadow_masks(
    camera: CameraIntrinsics, table: TablePlacement, lights: Sequence[Light], casters: Sequence[np.ndarray]
) -> list[np.ndarray]:
    """Per light, the share (H, W) float32 in [0, 1] of its light that the casters keep from the
    plane: the convex hull of each caster's points (N, 3) mm (camera frame) projected onto the
    plane along the light, filled and softened."""
    normal, origin = np.asarray(table.R[:, 2], float), np.asarray(table.t, float)
    K = camera.K
    masks = []
    for light in lights:
        mask = np.zeros((camera.height, camera.width), np.float32)
        for points in casters:
            height = (points - origin) @ normal
            if light.kind == "directional":
                travel = np.asarray(light.vector, float)
                if travel @ normal >= -1e-6:
                    continue  # the light runs along or up from the plane: no shadow on it
                on_plane = points - (height / (travel @ normal))[:, None] * travel
            else:
                position = np.asarray(light.vector, float)
                above = (position - origin) @ normal
                if above <= height.max() + 1.0:
                    continue  # the light is not above the whole caster
                on_plane = position + (above / (above - height))[:, None] * (points - position)
            on_plane = on_plane[on_plane[:, 2] > MIN_SHADOW_DEPTH_MM]
            if len(on_plane) < 3:
                continue
            uv = on_plane @ K.T
            pixels = np.round(uv[:, :2] / uv[:, 2:3] * 16.0)
            if np.abs(pixels).max() > 2**26:
                continue
            hull = cv2.convexHull(pixels.astype(np.int32))
            cv2.fillConvexPoly(mask, hull, 1.0, lineType=cv2.LINE_AA, shift=4)
        if mask.any():
            mask = cv2.GaussianBlur(mask, (0, 0), SHADOW_SOFTNESS_PX)
        masks.append(1.0 - np.clip(mask, 0.0, 1.0))
    return masks


def shade_table(
    camera: CameraIntrinsics,
    table: TablePlacement,
    texture: np.ndarray,
    lights: Sequence[Light],
    ambient: np.ndarray,
    casters: Sequence[np.ndarray] = (),
) -> tuple[np.ndarray, np.ndarray]:
    """The plane as the camera sees it: RGB (H, W, 3) uint8 (display values) and the mask (H, W)
    bool of pixels it covers. texture (h, w, 3) uint8 sRGB; lights in the camera frame; casters:
    point sets (N, 3) mm whose shadows fall on the plane (the objects' and distractors' hulls)."""
    points, mask = plane_points(camera, table)
    albedo = _texture_lookup(texture, table, points)
    normal = np.asarray(table.R[:, 2], np.float32)
    light_sum = np.zeros(points.shape, np.float32)
    for light, lit in zip(lights, shadow_masks(camera, table, lights, casters), strict=True):
        colour = np.asarray(light.colour, np.float32) * np.float32(light.intensity)
        if light.kind == "directional":
            n_dot_l = max(float(-np.asarray(light.vector) @ normal), 0.0)
            light_sum += (n_dot_l * lit)[..., None] * colour
            continue
        to_light = np.asarray(light.vector, np.float32) - points
        dist2 = np.maximum(np.sum(to_light * to_light, axis=-1), 1.0)
        dist = np.sqrt(dist2)
        n_dot_l = np.maximum(to_light @ normal / dist, 0.0)
        fade = np.ones_like(dist)
        if light.kind == "spot":
            scale = 1.0 / max(1e-3, math.cos(SPOT_INNER_CONE) - math.cos(SPOT_OUTER_CONE))
            along = np.clip(-(to_light / dist[..., None]) @ np.asarray(light.direction, np.float32), 0.0, 1.0)
            fade = np.clip(along * scale - math.cos(SPOT_OUTER_CONE) * scale, 0.0, 1.0) ** 2
        light_sum += (n_dot_l * fade * lit / dist2)[..., None] * colour
    linear = albedo * (np.asarray(ambient, np.float32) + np.float32(DIFFUSE) * light_sum)
    display = np.clip(linear, 0.0, 1.0) ** np.float32(1.0 / 2.2)
    rgb = np.round(display * 255.0).astype(np.uint8)
    rgb[~mask] = 0
    return rgb, mask
