"""`generate_dataset`: render a BOP-format synthetic dataset from one or more models folders.

Determinism: image i draws its scene, background and degradations from three streams spawned
from numpy's SeedSequence([seed, i]); nothing else is random, JSON is written in a fixed order,
and every render worker starts from the same state. The same seed therefore gives byte-identical
files for any number of workers. Workers are separate processes (spawned, each with one
OffscreenRenderer and its meshes uploaded once); the main process only gathers annotations.

CLI: `pvit6d synth MODELS_DIR [MODELS_DIR ...] OUT_DIR --images N [...]` (`add_synth_arguments`,
`run_synth`).
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import os
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from tqdm import tqdm

from pvit6d import __version__
from pvit6d.synth import bop_writer
from pvit6d.synth.annotations import ImageRecord, image_record
from pvit6d.synth.backgrounds import random_background
from pvit6d.synth.camera_setup import load_camera_json
from pvit6d.synth.degradations import composite, degrade
from pvit6d.synth.distractors import DistractorShape, build_distractor_pool
from pvit6d.synth.mesh_loading import ObjectModel, load_models
from pvit6d.synth.options import LAYOUTS, STYLES, TABLE_FOOTPRINTS, SynthOptions, make_options, options_to_json
from pvit6d.synth.scene_sampling import SceneSpec, sample_scene
from pvit6d.synth.shifted_style import photo_background, sensor_degrade
from pvit6d.synth.table_occluders import occluder_shapes
from pvit6d.synth.tabletop import RestingPoses, resting_poses, sample_tabletop_scene

SPLITS = ("train", "val", "test")
DISTRACTOR_POOL_SIZE = 16
CHUNK_SIZE = 4
TABLE_TEXTURE_PX = 512


@dataclass
class _Worker:
    """Per-process rendering state: renderer with uploaded meshes, pools, output paths."""

    models: list[ObjectModel]
    pool: list[DistractorShape]
    options: SynthOptions
    out_dir: Path
    split: str
    seed: int
    renderer: Any  # SceneRenderer (imported lazily: it selects the OpenGL platform)
    resting: list[RestingPoses]  # per model; empty unless the layout is "tabletop"

    @classmethod
    def create(cls, models: list[ObjectModel], options: SynthOptions, out_dir: Path, split: str, seed: int) -> _Worker:
        from pvit6d.synth.renderer import SceneRenderer

        pool = build_distractor_pool(DISTRACTOR_POOL_SIZE)
        occluders = occluder_shapes(models) if options.occluders_per_image[1] > 0 else []
        renderer = SceneRenderer(
            models, pool, options.camera.width, options.camera.height, options.max_instances_per_object, occluders
        )
        resting = [resting_poses(m.vertices) for m in models] if options.layout == "tabletop" else []
        return cls(models, pool, options, out_dir, split, seed, renderer, resting)

    def _scene(self, rng: np.random.Generator) -> SceneSpec:
        radii = [m.diameter / 2 for m in self.models]
        if self.options.layout == "tabletop":
            half_extents = np.array([np.abs(d.vertices).max(axis=0) for d in self.pool])
            return sample_tabletop_scene(rng, self.resting, radii, half_extents, self.options)
        return sample_scene(rng, radii, [d.radius for d in self.pool], self.options)

    def render_image(self, index: int) -> ImageRecord:
        """Render, degrade and write image `index`; return its annotations."""
        opts = self.options
        scene_id, im_id = divmod(index, opts.images_per_scene)
        scene_seq, background_seq, degrade_seq = np.random.SeedSequence([self.seed, index]).spawn(3)
        spec = self._scene(np.random.default_rng(scene_seq))
        shifted = opts.style == "shifted"
        make_background = photo_background if shifted else random_background
        background_rng = np.random.default_rng(background_seq)
        background = make_background(background_rng, opts.camera.height, opts.camera.width)
        table_texture = None
        if spec.table is not None:  # drawn after the background, so floating scenes keep their bytes
            table_texture = make_background(background_rng, TABLE_TEXTURE_PX, TABLE_TEXTURE_PX)
        rendered = self.renderer.render(spec, table_texture)
        image = composite(rendered.rgba, background)
        if shifted and opts.degrade:
            image = sensor_degrade(image, np.random.default_rng(degrade_seq))
        elif not shifted:
            image = degrade(image, np.random.default_rng(degrade_seq), opts)  # nothing where opts.degrade is off
        path = bop_writer.rgb_path(self.out_dir, self.split, scene_id, im_id, opts.image_format)
        path.parent.mkdir(parents=True, exist_ok=True)
        params = [cv2.IMWRITE_JPEG_QUALITY, opts.jpeg_quality] if opts.image_format == "jpg" else []
        if not cv2.imwrite(str(path), cv2.cvtColor(image, cv2.COLOR_RGB2BGR), params):
            raise OSError(f"could not write image {path}")
        if opts.write_masks:
            for k in range(len(spec.objects)):
                mask_path = bop_writer.mask_visib_path(self.out_dir, self.split, scene_id, im_id, k)
                mask_path.parent.mkdir(parents=True, exist_ok=True)
                cv2.imwrite(str(mask_path), np.where(rendered.instances == k, 255, 0).astype(np.uint8))
        return image_record(index, scene_id, im_id, spec, rendered, [m.obj_id for m in self.models])


_WORKER: _Worker | None = None
_WORKER_ERROR: BaseException | None = None


def _init_worker(models: list[ObjectModel], options: SynthOptions, out_dir: Path, split: str, seed: int) -> None:
    global _WORKER, _WORKER_ERROR
    cv2.setNumThreads(1)  # one process per core already; OpenCV's own threads would oversubscribe
    try:
        _WORKER = _Worker.create(models, options, out_dir, split, seed)
    except Exception as exc:  # reported by the first task: a failing initializer would be respawned forever
        _WORKER_ERROR = exc


def _render_in_worker(index: int) -> ImageRecord:
    if _WORKER is None:
        raise _WORKER_ERROR or RuntimeError("render worker not initialised")
    return _WORKER.render_image(index)


def _records(
    models: list[ObjectModel], options: SynthOptions, out_dir: Path, split: str, seed: int, images: int, workers: int
) -> Iterator[ImageRecord]:
    if workers == 1:
        worker = _Worker.create(models, options, out_dir, split, seed)
        try:
            for index in range(images):
                yield worker.render_image(index)
        finally:
            worker.renderer.close()
        return
    # One llvmpipe rasteriser thread per worker process (the processes already fill the cores).
    os.environ.setdefault("LP_NUM_THREADS", "1")
    context = multiprocessing.get_context("spawn")
    with context.Pool(workers, initializer=_init_worker, initargs=(models, options, out_dir, split, seed)) as pool:
        yield from pool.imap(_render_in_worker, range(images), chunksize=CHUNK_SIZE)


def generate_dataset(
    models_dirs: Sequence[Path],
    out_dir: Path,
    *,
    images: int,
    split: str = "train",
    seed: int = 0,
    workers: int | None = None,
    progress: bool = True,
    **options: Any,
) -> Path:
    """Render `images` scenes of the objects in `models_dirs` into the BOP dataset `out_dir`.

    models_dirs: BOP models folders (models_info.json + obj_XXXXXX.ply, mm); object ids must be
    unique across them. split: "train", "val" or "test" (test also writes test_targets_bop19.json).
    seed: non-negative; the same seed gives the same bytes whatever `workers` is (default: all
    cores). options: SynthOptions fields (unknown names are errors). Returns out_dir.
    """
    opts = make_options(**options)
    if not isinstance(images, int) or images < 1:
        raise ValueError(f"images must be a positive integer, got {images!r}")
    if split not in SPLITS:
        raise ValueError(f"split must be one of {SPLITS}, got {split!r}")
    if not isinstance(seed, int) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    workers = (os.cpu_count() or 1) if workers is None else workers
    if workers < 1:
        raise ValueError(f"workers must be at least 1, got {workers}")
    workers = min(workers, images)
    models_dirs = [Path(d) for d in models_dirs]
    out_dir = Path(out_dir)
    models = load_models(models_dirs)

    bop_writer.prepare_split_dir(out_dir, split, opts.overwrite)
    bop_writer.copy_models(models_dirs, models, out_dir)
    bop_writer.write_camera_json(out_dir, opts.camera)

    scene_records: list[ImageRecord] = []
    all_records: list[ImageRecord] = []
    stream = _records(models, opts, out_dir, split, seed, images, workers)
    for record in tqdm(stream, total=images, desc=f"synth {split}", unit="img", disable=not progress):
        if scene_records and record.scene_id != scene_records[0].scene_id:
            bop_writer.write_scene(out_dir, split, scene_records[0].scene_id, scene_records)
            scene_records = []
        scene_records.append(record)
        if split == "test":
            all_records.append(record)
    if scene_records:
        bop_writer.write_scene(out_dir, split, scene_records[0].scene_id, scene_records)
    if split == "test":
        bop_writer.write_test_targets(out_dir, bop_writer.bop19_targets(all_records, opts.min_visib_fract))
    info = {
        "generator": f"pvit6d {__version__} pvit6d.synth.generate",
        "images": images,
        "models_dirs": [str(d) for d in models_dirs],
        "obj_ids": [m.obj_id for m in models],
        "options": options_to_json(opts),
        "seed": seed,
        "split": split,
    }
    bop_writer.write_text_atomic(out_dir / f"synth_{split}.json", json.dumps(info, indent=2) + "\n")
    return out_dir


# -- command line -------------------------------------------------------------------------------


def add_synth_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of `pvit6d synth MODELS_DIR [MODELS_DIR ...] OUT_DIR --images N ...`."""
    d = SynthOptions()
    parser.add_argument(
        "paths",
        nargs="+",
        type=Path,
        metavar="MODELS_DIR [MODELS_DIR ...] OUT_DIR",
        help="one or more BOP models folders, then the output dataset folder",
    )
    parser.add_argument("--images", type=int, required=True, help="number of images to render")
    parser.add_argument("--split", choices=SPLITS, default="train", help="BOP split name (test adds targets)")
    parser.add_argument("--seed", type=int, default=0, help="random seed (same seed, same bytes)")
    parser.add_argument("--workers", type=int, default=None, help="render processes (default: all cores)")
    parser.add_argument("--images-per-scene", type=int, default=d.images_per_scene)
    parser.add_argument("--camera", type=Path, default=None, help="BOP camera.json (default: the LM-O camera)")
    parser.add_argument("--focal-jitter", type=float, default=d.focal_jitter, help="relative, e.g. 0.05")
    parser.add_argument("--principal-jitter-px", type=float, default=d.principal_jitter_px)
    pair = {"nargs": 2, "metavar": ("LO", "HI")}
    parser.add_argument("--objects-per-image", type=int, default=d.objects_per_image, **pair)
    parser.add_argument("--max-instances-per-object", type=int, default=d.max_instances_per_object)
    parser.add_argument("--distance-mm", type=float, default=d.distance_mm, **pair)
    parser.add_argument("--elevation-deg", type=float, default=d.elevation_deg, **pair)
    parser.add_argument("--azimuth-deg", type=float, default=d.azimuth_deg, **pair)
    parser.add_argument("--inplane-deg", type=float, default=d.inplane_deg, **pair)
    parser.add_argument("--distractors-per-image", type=int, default=d.distractors_per_image, **pair)
    parser.add_argument("--object-colour-jitter", type=float, default=d.object_colour_jitter,
                        help=f"per-channel tint of the mesh colours, U(-j, j) (default {d.object_colour_jitter})")
    parser.add_argument("--object-brightness", type=float, default=d.object_brightness, **pair,
                        help=f"factor on the mesh colours (default {d.object_brightness[0]} {d.object_brightness[1]})")
    parser.add_argument("--metallic", type=float, default=d.metallic, **pair,
                        help=f"objects' metallic factor (default {d.metallic[0]} {d.metallic[1]})")
    parser.add_argument("--roughness", type=float, default=d.roughness, **pair,
                        help=f"objects' roughness (default {d.roughness[0]} {d.roughness[1]})")
    parser.add_argument("--image-format", choices=("jpg", "png"), default=d.image_format)
    parser.add_argument("--jpeg-quality", type=int, default=d.jpeg_quality)
    parser.add_argument("--masks", action="store_true", help="also write mask_visib PNGs")
    parser.add_argument(
        "--min-visib-fract", type=float, default=d.min_visib_fract, help="test targets: minimum visible fraction"
    )
    parser.add_argument("--no-degrade", action="store_true", help="no blur, noise, JPEG or colour shifts")
    parser.add_argument("--style", choices=STYLES, default=d.style,
                   help="default (training) or shifted (photo backgrounds, spot lights, a sensor model; for tests)")
    parser.add_argument("--layout", choices=LAYOUTS, default=d.layout,
                        help="floating (objects at sampled view angles) or tabletop (resting on a textured plane)")
    parser.add_argument("--table-elevation-deg", type=float, default=d.table_elevation_deg, **pair,
                        help="tabletop: camera elevation above the plane")
    parser.add_argument("--table-roll-deg", type=float, default=d.table_roll_deg, **pair,
                        help="tabletop: camera roll about its optical axis")
    parser.add_argument("--table-tile-mm", type=float, default=d.table_tile_mm, **pair,
                        help="tabletop: side of one repeat of the table texture")
    parser.add_argument("--table-upright", type=float, default=d.table_upright,
                        help="tabletop: share of objects standing upright (model +z up) instead of in a "
                             f"stable pose of their convex hull (default {d.table_upright})")
    parser.add_argument("--table-footprint", choices=TABLE_FOOTPRINTS, default=d.table_footprint,
                        help="tabletop: keep objects apart by their bounding circles (times the separation) or "
                             "only by their footprints' outlines (packed side by side, hiding each other; "
                             f"default {d.table_footprint})")
    parser.add_argument("--cluster-probability", type=float, default=d.cluster_probability,
                        help=f"share of images whose objects are grouped around one point (default "
                             f"{d.cluster_probability})")
    parser.add_argument("--table-cluster-spread", type=float, default=d.table_cluster_spread, nargs=2,
                        metavar=("A", "B"), help="tabletop: grouped objects lie within a normal of standard "
                        "deviation A x their footprint radius + B mm about the group's point (default "
                        f"{d.table_cluster_spread[0]} {d.table_cluster_spread[1]})")
    parser.add_argument("--occluders-per-image", type=int, default=d.occluders_per_image, **pair,
                        help="tabletop: copies of the object meshes standing in front of objects, hiding part "
                             f"of them, never annotated (default {d.occluders_per_image[0]} "
                             f"{d.occluders_per_image[1]})")
    parser.add_argument("--occluder-size", type=float, default=d.occluder_size, **pair,
                        help="tabletop: an occluder's diameter as a multiple of the hidden object's (default "
                             f"{d.occluder_size[0]} {d.occluder_size[1]})")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing OUT_DIR/<split>")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def run_synth(args: argparse.Namespace) -> int:
    """Run `pvit6d synth` from parsed arguments; prints the dataset folder."""
    if len(args.paths) < 2:
        raise ValueError("pvit6d synth needs at least one MODELS_DIR and then OUT_DIR")
    *models_dirs, out_dir = args.paths
    options: dict[str, Any] = {
        "images_per_scene": args.images_per_scene,
        "focal_jitter": args.focal_jitter,
        "principal_jitter_px": args.principal_jitter_px,
        "objects_per_image": tuple(args.objects_per_image),
        "max_instances_per_object": args.max_instances_per_object,
        "distance_mm": tuple(args.distance_mm),
        "elevation_deg": tuple(args.elevation_deg),
        "azimuth_deg": tuple(args.azimuth_deg),
        "inplane_deg": tuple(args.inplane_deg),
        "distractors_per_image": tuple(args.distractors_per_image),
        "object_colour_jitter": args.object_colour_jitter,
        "object_brightness": tuple(args.object_brightness),
        "metallic": tuple(args.metallic),
        "roughness": tuple(args.roughness),
        "image_format": args.image_format,
        "jpeg_quality": args.jpeg_quality,
        "write_masks": args.masks,
        "min_visib_fract": args.min_visib_fract,
        "degrade": not args.no_degrade,
        "style": args.style,
        "layout": args.layout,
        "table_elevation_deg": tuple(args.table_elevation_deg),
        "table_roll_deg": tuple(args.table_roll_deg),
        "table_tile_mm": tuple(args.table_tile_mm),
        "table_upright": args.table_upright,
        "table_footprint": args.table_footprint,
        "table_cluster_spread": tuple(args.table_cluster_spread),
        "cluster_probability": args.cluster_probability,
        "occluders_per_image": tuple(args.occluders_per_image),
        "occluder_size": tuple(args.occluder_size),
        "overwrite": args.overwrite,
    }
    if args.camera is not None:
        options["camera"] = load_camera_json(args.camera)
    path = generate_dataset(
        models_dirs,
        out_dir,
        images=args.images,
        split=args.split,
        seed=args.seed,
        workers=args.workers,
        progress=not args.quiet,
        **options,
    )
    print(path)
    return 0
