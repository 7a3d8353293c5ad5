"""Offscreen scene rendering with pyrender on OSMesa: colour, instance ids and full silhouettes.

Importing this module selects OSMesa (PYOPENGL_PLATFORM=osmesa, unless the variable is already
set) before pyrender is imported; nothing else in pvit6d imports it at package import time.

The rendered world frame is the OpenCV camera frame, so an object's node pose is [R | t]; the
pyrender camera gets the OpenGL pose from `pvit6d.geometry.opengl`. pyrender maps a camera-frame
point to the window coordinate x_w = f x / z + c, and OpenGL samples pixel i at x_w = i + 0.5,
whereas OpenCV puts pixel i's centre at u = i: the principal point handed to pyrender is therefore
(cx + 0.5, cy + 0.5), which makes p = K (R X + t) land on the centre of the pixel it names.

One `SceneRenderer` per process holds one OffscreenRenderer and uploads every mesh once; a scene
only changes node poses, visibility, materials and lights. Passes per image: one shaded colour
pass whose alpha channel carries the instance id (object k drawn with alpha k + 1, distractors
255: the visible masks), then one flat pass per object that something may hide or that leaves
the image, drawn alone (its full silhouette).

pyrender internals used (pyrender-maintained 1.0.x, covered by tests/synth): the OSMesa platform's
RGBA buffer is read directly, `Renderer.render` is called without its depth read-back, the
shader-program cache is replaced (see `_ContextFreeProgramCache`) and opaque meshes are drawn
nearest first.
"""

from __future__ import annotations

import os

os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import pyrender
import trimesh
from OpenGL import GL
from pyrender.shader_program import ShaderProgram, ShaderProgramCache

from pvit6d.geometry.opengl import opencv_to_opengl_camera_pose
from pvit6d.synth.camera_setup import CameraIntrinsics
from pvit6d.synth.distractors import DistractorShape
from pvit6d.synth.mesh_loading import ObjectModel
from pvit6d.synth.render_result import BACKGROUND, RenderedScene, Silhouette
from pvit6d.synth.scene_sampling import Light, SceneSpec
from pvit6d.synth.table_shading import SPOT_INNER_CONE, SPOT_OUTER_CONE, shade_table, srgb_to_linear

Z_NEAR_MM = 10.0
Z_FAR_MM = 30_000.0

MAX_INSTANCES_PER_IMAGE = 254  # object k is drawn with alpha k + 1; 255 marks distractors
DISTRACTOR_ALPHA = 255
_FLAGS_COLOUR = pyrender.RenderFlags.NONE
_FLAGS_FLAT = pyrender.RenderFlags.FLAT


@dataclass(frozen=True)
class _Footprint:
    """Where a node can draw: inclusive pixel bounds (x0, y0, x1, y1) and depth range in mm."""

    box: tuple[int, int, int, int]
    z_min: float
    z_max: float

    def may_hide(self, other: _Footprint) -> bool:
        """Whether this node can cover any pixel of `other`: boxes overlap and it is not wholly behind."""
        a, b = self.box, other.box
        overlap = not (a[2] < b[0] or a[0] > b[2] or a[3] < b[1] or a[1] > b[3])
        return overlap and self.z_min < other.z_max


class RendererUnavailableError(OSError):
    """No usable OSMesa OpenGL context (library missing or another platform selected)."""


class _ContextFreeProgramCache(ShaderProgramCache):
    """pyrender's shader cache keyed without the OpenGL context object.

    pyrender keys cached programs by `OpenGL.contextdata.getContext()`, which under OSMesa returns a
    new pointer object on every call: every draw call then compiled (and leaked) a fresh shader
    program, about 40 % of the render time and unbounded memory growth. Each SceneRenderer owns
    exactly one context, so the shader files and defines are a sufficient key.
    """

    def get_program(
        self,
        vertex_shader: str,
        fragment_shader: str,
        geometry_shader: str | None = None,
        defines: dict[str, int] | None = None,
    ) -> ShaderProgram:
        defines = dict(defines or {})
        key = (vertex_shader, fragment_shader, geometry_shader, tuple(sorted(defines.items())))
        if key not in self._program_cache:
            path = os.path.join
            self._program_cache[key] = ShaderProgram(
                vertex_shader=path(self.shader_dir, vertex_shader),
                fragment_shader=path(self.shader_dir, fragment_shader),
                geometry_shader=None if geometry_shader is None else path(self.shader_dir, geometry_shader),
                defines=defines,
            )
        return self._program_cache[key]


def _pose(R: np.ndarray, t: np.ndarray, scale: np.ndarray | None = None) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R if scale is None else R * np.asarray(scale)[None, :]
    T[:3, 3] = t
    return T


def _make_mesh(
    vertices: np.ndarray, normals: np.ndarray, colours: np.ndarray, faces: np.ndarray, closed: bool
) -> pyrender.Mesh:
    """An initially hidden mesh with its own material; back faces are culled only when `closed`
    (outward-wound and watertight: culling then never changes the image)."""
    material = pyrender.MetallicRoughnessMaterial(
        baseColorFactor=[1.0, 1.0, 1.0, 1.0],
        metallicFactor=0.0,
        roughnessFactor=0.8,
        alphaMode="OPAQUE",
        doubleSided=not closed,
    )
    primitive = pyrender.Primitive(
        positions=vertices, normals=normals, color_0=colours, indices=faces, material=material
    )
    return pyrender.Mesh([primitive], is_visible=False)


class _LightOrderScene(pyrender.Scene):
    """A pyrender Scene whose light nodes come in the order of their names.

    pyrender keeps light nodes in sets, so the shader summed the lights in an order set by memory
    addresses: the same scene rendered in another process could differ by one grey level in
    some pixels. `SceneRenderer` names each light by its index in the scene's light list.
    """

    @property
    def light_nodes(self) -> list[pyrender.Node]:  # pyrender: a set; iterated to bind the lights
        return sorted(super().light_nodes, key=lambda n: n.name)


class SceneRenderer:
    """Renders `SceneSpec`s of a fixed set of models and distractor shapes at a fixed image size."""

    def __init__(
        self,
        models: Sequence[ObjectModel],
        distractors: Sequence[DistractorShape],
        width: int,
        height: int,
        max_instances_per_object: int = 1,
        occluders: Sequence[DistractorShape] = (),
    ) -> None:
        self.width, self.height = int(width), int(height)
        try:
            self._renderer = pyrender.OffscreenRenderer(self.width, self.height)
        except Exception as exc:  # missing libOSMesa, no GL 3.3 core profile, ...
            raise RendererUnavailableError(
                f"could not create an OSMesa OpenGL context ({exc!r}); install libosmesa6 (Debian/Ubuntu)"
            ) from exc
        if getattr(self._renderer._platform, "_buffer", None) is None:
            platform = os.environ.get("PYOPENGL_PLATFORM")
            self._renderer.delete()
            raise RendererUnavailableError(
                f"pvit6d.synth renders with OSMesa, but PYOPENGL_PLATFORM={platform!r} selected another "
                "OpenGL platform; unset it (or set it to 'osmesa') and install libosmesa6"
            )
        self._renderer._renderer._program_cache = _ContextFreeProgramCache()
        # Draw visible meshes nearest first, so the depth test rejects hidden fragments before
        # shading (pyrender draws opaque meshes farthest first, the most overdraw).
        self._renderer._renderer._sorted_mesh_nodes = _visible_nodes_front_to_back
        self._scene = _LightOrderScene(bg_color=[0.0, 0.0, 0.0, 0.0], ambient_light=[0.0, 0.0, 0.0])
        self._camera = pyrender.IntrinsicsCamera(fx=1.0, fy=1.0, cx=0.0, cy=0.0, znear=Z_NEAR_MM, zfar=Z_FAR_MM)
        self._scene.add(self._camera, pose=opencv_to_opengl_camera_pose(np.eye(4)))
        self._models = list(models)
        self._object_nodes: list[list[pyrender.Node]] = []
        for model in self._models:
            colours = np.concatenate(
                [srgb_to_linear(model.colours[:, :3] / 255.0), np.ones((len(model.colours), 1))], 1
            ).astype(np.float32)
            slots = []
            for _ in range(max_instances_per_object):
                mesh = _make_mesh(model.vertices, model.normals, colours, model.render_faces, model.closed)
                slots.append(self._scene.add(mesh, pose=np.eye(4)))
            self._object_nodes.append(slots)
        self._hull_points: dict[int, np.ndarray] = {}  # per mesh, once it first casts a shadow: its hull's vertices
        self._distractors = list(distractors)
        self._distractor_nodes = []  # the primitives, then the mesh occluders
        for shape in [*self._distractors, *occluders]:
            rgb = np.repeat(shape.pattern[:, None], 3, 1) if shape.colours is None else shape.colours
            colours = np.concatenate([rgb, np.ones((len(rgb), 1))], 1).astype(np.float32)
            mesh = _make_mesh(shape.vertices, shape.normals, colours, shape.faces, closed=False)
            self._distractor_nodes.append(self._scene.add(mesh, pose=np.eye(4)))

    def close(self) -> None:
        """Release the OpenGL context."""
        self._renderer.delete()

    # -- scene set-up ---------------------------------------------------------------------------

    def _set_camera(self, camera: CameraIntrinsics, shift: tuple[int, int] = (0, 0)) -> None:
        """OpenCV intrinsics -> pyrender (half-pixel offset, see module docstring); `shift` moves
        the viewport by whole pixels (renders the image region starting at pixel `shift`)."""
        self._camera.fx, self._camera.fy = camera.fx, camera.fy
        self._camera.cx = camera.cx + 0.5 - shift[0]
        self._camera.cy = camera.cy + 0.5 - shift[1]

    def _pose_nodes(self, spec: SceneSpec) -> tuple[list[pyrender.Node], list[pyrender.Node]]:
        object_nodes = []
        for k, placement in enumerate(spec.objects):
            node = self._object_nodes[placement.model_index][placement.slot]
            self._scene.set_pose(node, _pose(placement.R, placement.t))
            node.mesh.is_visible = True
            material = node.mesh.primitives[0].material
            # The shader writes alpha = baseColorFactor[3] (opaque mode): it carries the instance id.
            material.baseColorFactor = np.append(np.asarray(placement.colour_factor, dtype=np.float64), (k + 1) / 255)
            material.metallicFactor = placement.metallic
            material.roughnessFactor = placement.roughness
            object_nodes.append(node)
        distractor_nodes = []
        first_occluder = len(self._distractors)
        placements = [(p.pool_index, p) for p in spec.distractors]
        placements += [(first_occluder + p.pool_index, p) for p in spec.occluders]
        held = len(self._distractor_nodes) - first_occluder
        if any(not 0 <= p.pool_index < held for p in spec.occluders):
            raise ValueError(
                f"the scene places occluders {[p.pool_index for p in spec.occluders]}, but the renderer holds "
                f"{held} occluder meshes (one per model; pass occluders=occluder_shapes(models))"
            )
        for node_index, placement in placements:
            node = self._distractor_nodes[node_index]
            self._scene.set_pose(node, _pose(placement.R, placement.t, placement.scale))
            node.mesh.is_visible = True
            material = node.mesh.primitives[0].material
            material.baseColorFactor = np.append(srgb_to_linear(placement.colour), DISTRACTOR_ALPHA / 255)
            material.metallicFactor = placement.metallic
            material.roughnessFactor = placement.roughness
            distractor_nodes.append(node)
        return object_nodes, distractor_nodes

    def _add_lights(self, lights: Sequence[Light], ambient: np.ndarray) -> list[pyrender.Node]:
        self._scene.ambient_light = np.asarray(ambient, dtype=np.float64)
        nodes = []
        for index, light in enumerate(lights):
            pose = np.eye(4)
            if light.kind == "directional":
                # A pyrender directional light shines along its node's -z axis.
                pose[:3, :3] = _frame_with_z(-np.asarray(light.vector))
                light_object = pyrender.DirectionalLight(color=light.colour, intensity=light.intensity)
            elif light.kind == "spot":
                # A pyrender spot light also shines along its node's -z axis, from the node's origin.
                pose[:3, :3] = _frame_with_z(-np.asarray(light.direction))
                pose[:3, 3] = light.vector
                light_object = pyrender.SpotLight(color=light.colour, intensity=light.intensity,
                                                  innerConeAngle=SPOT_INNER_CONE, outerConeAngle=SPOT_OUTER_CONE)
            else:
                pose[:3, 3] = light.vector
                light_object = pyrender.PointLight(color=light.colour, intensity=light.intensity)
            # named by index, which _LightOrderScene sorts by (zero-padded: the string order is the index order)
            nodes.append(self._scene.add(light_object, name=f"light{index:03d}", pose=pose))
        return nodes

    # -- rendering ------------------------------------------------------------------------------

    def _draw(self, flags: int) -> np.ndarray:
        """One pass into the OSMesa buffer; returns it as (H, W, 4) uint8, top image row first.

        Calls pyrender's Renderer directly (OffscreenRenderer.render would also read back and
        convert a float depth image on every pass, which these passes never use). OSMesa renders
        straight into the platform's RGBA buffer, so no glReadPixels copy is needed either.
        """
        platform = self._renderer._platform
        platform.make_current()
        self._renderer._renderer.render(self._scene, flags, None)
        GL.glFinish()
        return np.asarray(platform._buffer).reshape(self.height, self.width, 4)[::-1]

    def render(self, spec: SceneSpec, table_texture: np.ndarray | None = None) -> RenderedScene:
        """Colour pass (alpha = instance id), then one silhouette per object (see `Silhouette`).

        A table-top scene (spec.table set) also shows its support plane, textured with
        `table_texture` (h, w, 3) uint8 and shadowed by the objects and distractors
        (`table_shading`), wherever OpenGL drew nothing: the camera is above the plane and
        everything rests on it, so the plane hides nothing and takes no part in the silhouettes.
        """
        if spec.table is not None and table_texture is None:
            raise ValueError("a table-top scene needs a table texture (h, w, 3) uint8")
        if (spec.camera.width, spec.camera.height) != (self.width, self.height):
            raise ValueError(
                f"scene camera is {spec.camera.width}x{spec.camera.height}, renderer is {self.width}x{self.height}"
            )
        if len(spec.objects) > MAX_INSTANCES_PER_IMAGE:
            raise ValueError(f"at most {MAX_INSTANCES_PER_IMAGE} objects per image, got {len(spec.objects)}")
        object_nodes, distractor_nodes = self._pose_nodes(spec)
        light_nodes = self._add_lights(spec.lights, spec.ambient)
        try:
            self._set_camera(spec.camera)
            rgba = self._draw(_FLAGS_COLOUR).copy()
            alpha = rgba[..., 3]
            instances = np.where((alpha > 0) & (alpha < DISTRACTOR_ALPHA), alpha.astype(np.int16) - 1, BACKGROUND)
            rgba[..., 3] = np.where(alpha > 0, 255, 0).astype(np.uint8)
            if spec.table is not None:
                self._draw_table(spec, table_texture, object_nodes + distractor_nodes, rgba)
            nodes = object_nodes + distractor_nodes
            footprints = [self._footprint(spec, n) for n in nodes]
            silhouettes = []
            for k in range(len(object_nodes)):
                silhouettes.append(self._silhouette(spec, k, nodes, footprints, instances))
        finally:
            for node in light_nodes:
                self._scene.remove_node(node)
            for node in object_nodes + distractor_nodes:
                node.mesh.is_visible = False
        return RenderedScene(rgba=rgba, instances=instances.astype(np.int16), silhouettes=tuple(silhouettes))

    def _draw_table(
        self, spec: SceneSpec, texture: np.ndarray, casters: list[pyrender.Node], rgba: np.ndarray
    ) -> None:
        """Fill the pixels of `rgba` where nothing was drawn with the shaded plane (alpha 255)."""
        hulls = []
        for node in casters:
            key = id(node.mesh)
            if key not in self._hull_points:
                self._hull_points[key] = _hull_vertices(node.mesh.primitives[0].positions)
            T = self._scene.get_pose(node)
            hulls.append(self._hull_points[key] @ T[:3, :3].T + T[:3, 3])
        table_rgb, covered = shade_table(spec.camera, spec.table, texture, spec.lights, spec.ambient, hulls)
        empty = (rgba[..., 3] == 0) & covered
        rgba[empty, :3] = table_rgb[empty]
        rgba[empty, 3] = 255

    def _footprint(self, spec: SceneSpec, node: pyrender.Node) -> _Footprint:
        """Pixel bounds containing every pixel the node can cover, and its depth range (mm)."""
        T = self._scene.get_pose(node)
        vertices = node.mesh.primitives[0].positions
        cam = vertices @ T[:3, :3].T + T[:3, 3]
        z = np.maximum(cam[:, 2], Z_NEAR_MM)
        u = spec.camera.fx * cam[:, 0] / z + spec.camera.cx
        v = spec.camera.fy * cam[:, 1] / z + spec.camera.cy
        box = (
            int(np.floor(u.min())) - 1,
            int(np.floor(v.min())) - 1,
            int(np.ceil(u.max())) + 1,
            int(np.ceil(v.max())) + 1,
        )
        return _Footprint(box, float(z.min()), float(z.max()))

    def _silhouette(
        self,
        spec: SceneSpec,
        k: int,
        nodes: list[pyrender.Node],
        footprints: list[_Footprint],
        instances: np.ndarray,
    ) -> Silhouette:
        """Full silhouette of object k: from the instance map when nothing can hide any of it
        (no other footprint overlaps its box, or all overlapping ones lie entirely behind it),
        else drawn alone (flat shading, all other meshes hidden), tiled when it leaves the image."""
        mine = footprints[k]
        x0, y0, x1, y1 = mine.box
        inside = x0 >= 0 and y0 >= 0 and x1 < self.width and y1 < self.height
        unhidden = all(not f.may_hide(mine) for j, f in enumerate(footprints) if j != k)
        if inside and unhidden:
            window = instances[y0 : y1 + 1, x0 : x1 + 1] == k
            return _silhouette_from_mask(window, x0, y0, self.width, self.height)
        for j, node in enumerate(nodes):
            node.mesh.is_visible = j == k
        count_all = count_in = 0
        corners: list[tuple[int, int, int, int]] = []
        # Tiles of the image size; the camera moves by whole pixels so the pixel grid is unchanged.
        tiles_x = [0] if inside else range(x0, x1 + 1, self.width)
        tiles_y = [0] if inside else range(y0, y1 + 1, self.height)
        try:
            for oy in tiles_y:
                for ox in tiles_x:
                    self._set_camera(spec.camera, shift=(ox, oy))
                    # Only the part of the tile inside the object's box can be covered.
                    ax0, ay0 = max(x0 - ox, 0), max(y0 - oy, 0)
                    ax1, ay1 = min(x1 - ox, self.width - 1), min(y1 - oy, self.height - 1)
                    mask = self._draw(_FLAGS_FLAT)[ay0 : ay1 + 1, ax0 : ax1 + 1, 3] > 0
                    part = _silhouette_from_mask(mask, ox + ax0, oy + ay0, self.width, self.height)
                    count_all += part.count_all
                    count_in += part.count_in_image
                    if part.box is not None:
                        corners.append(part.box)
        finally:
            self._set_camera(spec.camera)
            for node in nodes:
                node.mesh.is_visible = True
        if not corners:
            return Silhouette(0, 0, None)
        c = np.array(corners)
        box = (int(c[:, 0].min()), int(c[:, 1].min()), int(c[:, 2].max()), int(c[:, 3].max()))
        return Silhouette(count_all=count_all, count_in_image=count_in, box=box)


def _visible_nodes_front_to_back(scene: pyrender.Scene) -> list[pyrender.Node]:
    """Replacement for pyrender's Renderer._sorted_mesh_nodes (all meshes here are opaque)."""
    nodes = [n for n in scene.mesh_nodes if n.mesh.is_visible]
    return sorted(nodes, key=lambda n: float(np.linalg.norm(scene.get_pose(n)[:3, 3])))


def _silhouette_from_mask(mask: np.ndarray, ox: int, oy: int, width: int, height: int) -> Silhouette:
    """Counts and bounds of a tile mask whose pixel (0, 0) is image pixel (ox, oy)."""
    ys, xs = np.nonzero(mask)
    if len(xs) == 0:
        return Silhouette(0, 0, None)
    xs = xs + ox
    ys = ys + oy
    in_image = int(np.count_nonzero((xs >= 0) & (xs < width) & (ys >= 0) & (ys < height)))
    return Silhouette(len(xs), in_image, (int(xs.min()), int(ys.min()), int(xs.max()), int(ys.max())))


def _hull_vertices(vertices: np.ndarray) -> np.ndarray:
    """The vertices (M, 3) of the convex hull of `vertices` (N, 3)."""
    return np.asarray(trimesh.convex.convex_hull(np.asarray(vertices, dtype=np.float64)).vertices)


def _frame_with_z(z: np.ndarray) -> np.ndarray:
    """A rotation (3, 3) whose third column is the unit vector along z."""
    z = z / np.linalg.norm(z)
    helper = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    return np.stack([x, np.cross(z, x), z], axis=1)
