"""Synthetic RGB-D datasets with truth: scene -> camera poses -> render -> sensor -> files.

Layout written by :func:`write_rgbd_dataset` (``DIR``)::

    color/NAME.png        uint8 RGB (sensor colour, registered)
    depth/NAME.png        uint16, units of 1/depth_scale metres (1000: millimetres), 0 missing
    instances/NAME.png    uint16 instance id map of the perfect render (0 background, fruit ids)
    intrinsics.json       Open3D PinholeCameraIntrinsic layout + depth_scale
    annotations.json      COCO instances (RLE or polygon masks of the visible fruit parts)
    truth.json            see TRUTH_SCHEMA below

``truth.json``::

    {"format": "pomona-synth-rgbd", "version": 1, "seed": int, "sensor": str, "lighting": str,
     "realism": {"level": "ideal" | "field" | "custom", "settings": {...} (field and custom),
                 "sequence": {"depth_offset_mm", "depth_relative", "registration_px"} (the same)},
     "depth_scale": 1000.0, "intrinsics": {...Open3D layout...},
     "occlusion_classes": {"easy_min_visible": 0.95, "hard_max_visible": 0.40},
     "scene": {"n_fruits", "n_leaves", "species", "contact_pairs": [[i, j], ...],
               "fruits": [{"id", "kind", "shape", "cultivar", "center_world": [x, y, z],
                           "origin_world", "world_from_fruit": 3x3 rows, "diameter_m", "diameter_mm",
                           "sphere_equivalent_diameter_mm", "height_mm"}]},
     "frames": [{"name", "color", "depth", "instances", "distance_m",
                 "color_sha256", "depth_sha256": the images' fingerprints (synth.truth.image_digests),
                 "world_from_cam": 4x4 rows, "cam_from_world": 4x4 rows,
                 "touching_pairs": [[i, j], ...], "overlapping_pairs": [[i, j], ...],
                 "fruits": [{"id", "kind", "shape", "cultivar", "center_world", "center_cam",
                             "origin_world", "diameter_m", "diameter_mm",
                             "sphere_equivalent_diameter_mm", "bbox_xyxy" (or null), "visible_pixels",
                             "full_pixels", "visible_fraction", "occlusion", "truncated",
                             "depth_pixels": visible pixels with a sensor depth reading,
                             "mask_rle": COCO compressed RLE of the visible mask (or null)}]}]}

A fruit's ``diameter_*`` is the calliper's largest diameter across its stem axis
(:attr:`pomona.synth.shapes.FruitShape.max_diameter`), ``sphere_equivalent_diameter_mm`` that of
the sphere of the same volume. With ``realism="field"`` the depth is what a real time-of-flight
sensor gives (:mod:`pomona.synth.realism`: its own resolution registered onto colour, occlusion
shadow, mixed pixels, multipath, skin depth, systematic and registration errors, irregular fruit
at any orientation); ``"ideal"`` is :func:`pomona.synth.sensors.simulate`.

A fruit's ``center_*`` is its middle (the centre of its body's bounding box in its own frame,
:attr:`pomona.synth.shapes.FruitShape.center`), ``origin_world`` the origin of its shape's frame.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pomona._rng import as_rng
from pomona.camera import CameraIntrinsics
from pomona.errors import InputError
from pomona.io.atomic import write_bytes_atomic, write_json_atomic
from pomona.io.coco import CocoImage, coco_document, encode_rle, write_coco
from pomona.io.rgbd import DEFAULT_DEPTH_SCALE, write_color_png, write_depth_png, write_intrinsics
from pomona.synth.realism import (
    DEPTH_CAMERAS,
    FieldRealism,
    draw_sequence_errors,
    get_realism,
    simulate_field,
)
from pomona.synth.render import get_lighting, render
from pomona.synth.scene import Scene, SceneConfig, make_scene, rgbd_camera_poses
from pomona.synth.sensors import get_sensor, simulate
from pomona.synth.texture import APPLE_CULTIVARS
from pomona.synth.truth import (
    EASY_MIN_VISIBLE,
    HARD_MAX_VISIBLE,
    FrameTruth,
    frame_truth,
    image_digests,
)


@dataclass(frozen=True)
class RGBDDatasetSpec:
    """What :func:`write_rgbd_dataset` generates.

    Attributes:
        frames: number of frames.
        sensor: sensor name (see :data:`pomona.synth.sensors.SENSORS`).
        seed: seed of everything (scene, poses, noise).
        distances_m: camera-to-row distances cycled over the frames.
        n_fruits, n_leaves, species: the scene.
        cultivars: apple colours drawn from (see :data:`pomona.synth.scene.APPLE_CULTIVARS`).
        lighting: preset name.
        resolution: output (width, height) or ``None`` for the sensor's default.
        segmentation: COCO masks as "rle" or "polygon".
        realism: "ideal", "field" or a :class:`pomona.synth.realism.FieldRealism`.
        apple_diameter_m: (min, max) of the apples' true diameters, metres.
        labels: ``False`` writes a bare sequence (the orchard's trees,
            :func:`pomona.synth.orchard.write_tree`): no ``instances/`` nor
            ``annotations.json``, and each frame's entry in ``truth.json`` only
            its ``name``, ``world_from_cam`` and :func:`frame_truth_json` (its fruits without
            ``sphere_equivalent_diameter_mm``).
    """

    frames: int = 3
    sensor: str = "kinect_v2"
    seed: int = 0
    distances_m: tuple[float, ...] = (1.0, 1.2, 1.5)
    n_fruits: int = 30
    n_leaves: int = 600
    species: str = "apple"
    cultivars: tuple[str, ...] = APPLE_CULTIVARS
    lighting: str = "cloudy"
    resolution: tuple[int, int] | None = None
    segmentation: str = "rle"
    realism: str | FieldRealism = "ideal"
    apple_diameter_m: tuple[float, float] = (0.065, 0.090)
    labels: bool = True

    def __post_init__(self) -> None:
        if not 1 <= self.frames <= 10000:
            raise InputError(f"frames must be in [1, 10000], got {self.frames}")
        get_sensor(self.sensor)
        if get_realism(self.realism) is not None and self.sensor not in DEPTH_CAMERAS:
            raise InputError(
                f"realism '{self.realism}' models time-of-flight sensors "
                f"({', '.join(DEPTH_CAMERAS)}), not {self.sensor}; use realism='ideal'"
            )
        get_lighting(self.lighting)


def _fruit_truth_json(t) -> dict:
    return {
        "id": t.id,
        "kind": t.kind,
        "shape": t.shape,
        "cultivar": t.cultivar,
        "center_world": [float(v) for v in t.center_world],
        "center_cam": [float(v) for v in t.center_cam],
        "origin_world": [float(v) for v in t.origin_world],
        "diameter_m": float(t.diameter_m),
        "diameter_mm": float(t.diameter_m * 1000),
        "bbox_xyxy": list(t.bbox_xyxy) if t.bbox_xyxy is not None else None,
        "visible_pixels": t.visible_pixels,
        "full_pixels": t.full_pixels,
        "visible_fraction": t.visible_fraction,
        "occlusion": t.occlusion,
        "truncated": t.truncated,
    }


def scene_truth_json(scene: Scene) -> dict:
    return {
        "n_fruits": len(scene.fruits),
        "n_leaves": len(scene.leaves),
        "species": scene.config.species,
        "contact_pairs": [list(p) for p in scene.contact_pairs],
        "fruits": [
            {
                "id": f.id,
                "kind": f.kind,
                "shape": f.shape.name,
                "cultivar": f.cultivar,
                "center_world": [float(v) for v in f.middle_world],
                "origin_world": [float(v) for v in f.center_world],
                "world_from_fruit": f.world_from_fruit.tolist(),
                "diameter_m": f.diameter_m,
                "diameter_mm": f.diameter_m * 1000,
                "sphere_equivalent_diameter_mm": f.shape.sphere_equivalent_diameter * 1000,
                "height_mm": f.shape.height * 1000,
            }
            for f in scene.fruits
        ],
    }


def frame_truth_json(
    truth: FrameTruth, instance_ids: np.ndarray, depth_m: np.ndarray | None = None
) -> dict:
    """A frame's ``truth.json`` entry; with the sensor's ``depth_m`` (H, W metres, 0 missing),
    each fruit also gets ``depth_pixels``: its visible pixels with a depth reading (a fruit
    outside the depth camera's view, or in a hole of the depth image, has none)."""
    rows = []
    valid = depth_m > 0 if depth_m is not None else None
    for t in truth.fruits:
        d = _fruit_truth_json(t)
        d["mask_rle"] = encode_rle(instance_ids == t.id) if t.visible_pixels else None
        if valid is not None:
            d["depth_pixels"] = int(np.count_nonzero(valid & (instance_ids == t.id)))
        rows.append(d)
    return {
        "touching_pairs": [list(p) for p in truth.touching_pairs],
        "overlapping_pairs": [list(p) for p in truth.overlapping_pairs],
        "fruits": rows,
    }


def truth_document(
    fmt: str, seed: int, sensor: str, lighting: str, intr: CameraIntrinsics, scene, frames
) -> dict:
    """A ``truth.json`` document: the run's settings, the occlusion classes' bounds, the scene
    and the ``frames`` entries (:func:`frame_truth_json` plus each frame's own keys)."""
    return {
        "format": fmt,
        "version": 1,
        "seed": seed,
        "sensor": sensor,
        "lighting": lighting,
        "depth_scale": DEFAULT_DEPTH_SCALE,
        "intrinsics": intr.to_open3d_dict(),
        "occlusion_classes": {
            "easy_min_visible": EASY_MIN_VISIBLE,
            "hard_max_visible": HARD_MAX_VISIBLE,
        },
        "scene": scene_truth_json(scene),
        "frames": frames,
    }


def _realism_json(spec: RGBDDatasetSpec, realism: FieldRealism | None, seq) -> dict:
    if realism is None:
        return {"level": "ideal"}
    level = spec.realism if isinstance(spec.realism, str) else "custom"
    return {"level": level, "settings": realism.to_json(), "sequence": seq.to_json()}


def _make_scene(spec: RGBDDatasetSpec, realism: FieldRealism | None, seed: int) -> Scene:
    shapes = {}
    if realism is not None:
        shapes = {"shape_jitter": realism.shape_jitter, "max_tilt_rad": realism.max_tilt_rad}
    return make_scene(
        SceneConfig(
            n_fruits=spec.n_fruits,
            n_leaves=spec.n_leaves,
            species=spec.species,
            cultivars=tuple(spec.cultivars),
            apple_diameter_m=spec.apple_diameter_m,
            **shapes,
        ),
        seed=seed,
    )


def _frame_entry(
    out: Path, spec: RGBDDatasetSpec, i: int, name: str, pose: np.ndarray, fj: dict, sphere_eq
) -> dict:
    """Frame ``i``'s (``name``'s) ``truth.json`` entry from its :func:`frame_truth_json` ``fj``."""
    if not spec.labels:
        return {"name": name, "world_from_cam": pose.tolist(), **fj}
    for row in fj["fruits"]:
        row["sphere_equivalent_diameter_mm"] = sphere_eq[row["id"]]
    entry = {
        "name": name,
        "color": f"color/{name}.png",
        "depth": f"depth/{name}.png",
        "instances": f"instances/{name}.png",
        "distance_m": float(spec.distances_m[i % len(spec.distances_m)]),
        "world_from_cam": pose.tolist(),
        "cam_from_world": np.linalg.inv(pose).tolist(),
        **fj,
    }
    entry.update(image_digests(out, entry))
    return entry


def write_rgbd_dataset(out_dir: str | Path, spec: RGBDDatasetSpec) -> dict:
    """Generate and write a synthetic RGB-D dataset (see the module docstring; with
    ``spec.labels`` off, the bare sequence :class:`RGBDDatasetSpec` says); returns truth.json."""
    import cv2

    out = Path(out_dir)
    sensor = get_sensor(spec.sensor)
    realism = get_realism(spec.realism)
    intr: CameraIntrinsics = sensor.output_intrinsics(spec.resolution)
    rng = as_rng(spec.seed)
    scene_seed, pose_seed, noise_seed = (int(v) for v in rng.integers(0, 2**31 - 1, 3))
    scene = _make_scene(spec, realism, scene_seed)
    poses = rgbd_camera_poses(scene, spec.frames, spec.distances_m, rng=pose_seed)
    noise_rng = as_rng(noise_seed)
    seq = draw_sequence_errors(realism, noise_rng) if realism is not None else None
    light = get_lighting(spec.lighting)
    images, anns, frames = [], [], []
    sphere_eq = {f.id: f.shape.sphere_equivalent_diameter * 1000 for f in scene.fruits}
    for i, pose in enumerate(poses):
        name = f"frame_{i:05d}"
        r = render(scene, intr, pose, light)
        if realism is None:
            sf = simulate(r, sensor, noise_rng, exposure=light.exposure)
        else:
            sf, _ = simulate_field(
                scene, r, sensor, realism, seq, noise_rng, lighting=light, exposure=light.exposure
            )
        write_color_png(out / "color" / f"{name}.png", sf.color)
        write_depth_png(out / "depth" / f"{name}.png", sf.depth_m, DEFAULT_DEPTH_SCALE)
        truth = frame_truth(scene, r)
        fj = frame_truth_json(truth, r.instance_ids, sf.depth_m)
        frames.append(_frame_entry(out, spec, i, name, pose, fj, sphere_eq))
        if spec.labels:
            _, buf = cv2.imencode(".png", r.instance_ids.astype(np.uint16))
            write_bytes_atomic(out / "instances" / f"{name}.png", buf.tobytes())
            images.append(CocoImage(i + 1, f"color/{name}.png", intr.width, intr.height))
            anns += _annotations(i + 1, truth, r.instance_ids)
    write_intrinsics(out, intr, DEFAULT_DEPTH_SCALE)
    if spec.labels:
        coco = coco_document(images, anns, segmentation=spec.segmentation)
        write_coco(out / "annotations.json", coco)
    doc = truth_document(
        "pomona-synth-rgbd", spec.seed, sensor.name, light.name, intr, scene, frames
    )
    doc["realism"] = _realism_json(spec, realism, seq)
    write_json_atomic(out / "truth.json", doc)
    return doc


def _annotations(image_id: int, truth: FrameTruth, instance_ids: np.ndarray) -> list[tuple]:
    """COCO annotation rows of a frame's visible fruits."""
    rows = []
    for t in truth.fruits:
        if t.visible_pixels == 0:
            continue
        extra = {"fruit_id": t.id, "occlusion": t.occlusion, "visible_fraction": t.visible_fraction}
        rows.append((image_id, t.kind, instance_ids == t.id, extra))
    return rows
