"""The RGB-D road: colour + registered depth in, located and sized fruits out.

Per frame: 2D instances (:mod:`pomona.segment2d`) -> the frustum of 3D points behind each
(:mod:`pomona.rgbd.frustum`) -> the points of each fruit in it, touching fruits split and the background
seen through the mask's edge dropped (:mod:`pomona.rgbd.separate`: manifold OPTICS, sphere splits) ->
masks grown where the depth shows more of the fruit than the colour did (:mod:`pomona.rgbd.grow`) ->
what those fruits left of each instance's mask separated in turn (a fruit mostly hidden behind
another, merged into its instance: :func:`pomona.rgbd.separate.leftovers`) -> outline + depth + sphere
sizing (:mod:`pomona.rgbd.sizing`) -> duplicates removed, sizes combined with the frame's size
distribution. This module composes those stages.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from dataclasses import dataclass, field
from functools import lru_cache
from typing import NamedTuple

import numpy as np

from pomona._rng import RngLike, as_rng
from pomona.camera import CameraIntrinsics
from pomona.errors import InputError, PomonaError
from pomona.records import FruitRecord, make_record
from pomona.rgbd.candidate import Candidate
from pomona.rgbd.dedupe import dedupe_fruits
from pomona.rgbd.depth_noise import noise_sigma, second_differences
from pomona.rgbd.detections import FruitDetection, mask_box
from pomona.rgbd.frustum import Frustum, frustum_points
from pomona.rgbd.grow import GrowConfig, ab_channels, grow_masks
from pomona.rgbd.plausibility import PlausibilityConfig, PlausibilityWarning, check_frame
from pomona.rgbd.separate import LeftoverConfig, SeparateConfig, leftovers, separate_fruits
from pomona.rgbd.sizing import (
    SizingConfig,
    measure_fruit_rgbd,
    reusable_sphere,
    shrink_to_population,
    state_disagreement,
    state_mask_edge,
    state_tall_doubt,
)
from pomona.segment2d import Instance, Segmenter, make_segmenter, masks_complete

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class RGBDConfig:
    """Options of the RGB-D road (all lengths in metres): the road's own, and each stage's.

    Attributes:
        segmenter: name of the 2D segmenter (see :func:`pomona.segment2d.make_segmenter`).
        segmenter_options: keyword options for it.
        z_range: depth range of the frustum points.
        min_mask_px: smallest instance mask considered.
        min_points: fewest valid depth points behind an instance.
        separate: the separation of each frustum into fruits (OPTICS, sphere splits, the mask's
            trim; :class:`pomona.rgbd.separate.SeparateConfig`).
        grow: the mask growth (:class:`pomona.rgbd.grow.GrowConfig`): each fruit gets the pixels
            inside its fitted sphere's outline whose depth lies on it; pieces that do not touch
            the mask and look like the fruit too, unless the segmenter says its masks are
            complete (:func:`pomona.segment2d.masks_complete`).
        leftovers: the fruits found in what the others left of their instances' masks
            (:class:`pomona.rgbd.separate.LeftoverConfig`).
        sizing: the sizing stage's options (:class:`pomona.rgbd.sizing.SizingConfig`); its size
            prior, inlier distance and point subset (``sizing.sphere``) are the fruit's sphere
            model, which the separation and the mask growth fit with too.
        inlier_noise_sigmas: the measuring spheres' RANSAC inlier distance is at least this
            many times the frame's depth noise, measured on its instances
            (:mod:`pomona.rgbd.depth_noise`; ``sizing.ransac_max_distance`` suits time-of-flight
            depth, stereo depth is several times noisier; 2-5 tried on the benchmark and the
            validation set, 3 best); 0: always ``sizing.ransac_max_distance``.
        duplicate_fraction: two fruits closer than this fraction of the sum of their radii are
            one fruit seen through two instances.
        pointnet: a trained PointNet (:mod:`pomona.pointnet`, a ``.onnx`` export or a ``.pt``)
            run on each candidate's points before the sizing: only the points it keeps are
            sized, and its box centre joins the fruit's centre (None: the geometric stages
            alone).
        plausibility: the checks of the frame's calibration and images
            (:mod:`pomona.rgbd.plausibility`); they warn, and change no fruit.
    """

    segmenter: str = "color"
    segmenter_options: dict = field(default_factory=dict)
    z_range: tuple[float, float] = (0.2, 5.0)
    min_mask_px: int = 30
    min_points: int = 20
    separate: SeparateConfig = field(default_factory=SeparateConfig)
    grow: GrowConfig = field(default_factory=GrowConfig)
    leftovers: LeftoverConfig = field(default_factory=LeftoverConfig)
    sizing: SizingConfig = field(default_factory=SizingConfig)
    inlier_noise_sigmas: float = 3.0
    duplicate_fraction: float = 0.5
    pointnet: str | None = None
    plausibility: PlausibilityConfig = field(default_factory=PlausibilityConfig)


@dataclass(frozen=True)
class FrameResult:
    """The fruits of one frame and the time each stage took (seconds).

    ``n_instances``: the 2D instances the segmenter gave; ``n_no_depth``: those of them with too
    few depth readings to be located (outside the depth camera's field of view, which on an
    Azure Kinect is narrower than the colour camera's, or in a hole of the depth image).
    ``depth_noise``: the depth noise's standard deviation measured on the instances, metres
    (None where too little depth was valid). ``warnings``: what makes the frame's calibration
    or images implausible (:mod:`pomona.rgbd.plausibility`; fruits measured outside the size
    prior, which are left out, among them).
    """

    name: str
    fruits: tuple[FruitDetection, ...]
    timings: dict
    n_instances: int
    n_no_depth: int = 0
    depth_noise: float | None = None
    warnings: tuple[PlausibilityWarning, ...] = ()


_WINDOW_MARGIN_PX = 8


def _view(a: np.ndarray, win: tuple[int, int, int, int]) -> np.ndarray:
    """The (y0, y1, x0, x1) window ``win`` of image ``a`` (a view, not a copy)."""
    return a[win[0] : win[1], win[2] : win[3]]


def _view_or_none(a: np.ndarray | None, win: tuple[int, int, int, int]) -> np.ndarray | None:
    return None if a is None else _view(a, win)


@lru_cache(maxsize=256)
def _camera(intrinsics: CameraIntrinsics, win: tuple[int, int, int, int]) -> CameraIntrinsics:
    """The camera of window ``win`` (y0, y1, x0, x1) of the image (made once: both are frozen,
    and every fruit asks for its window's several times)."""
    return intrinsics.crop(win[2], win[0], win[3] - win[2], win[1] - win[0])


def _instance_window(inst: Instance, margin: int) -> tuple[int, int, int, int]:
    """:func:`_window` of an instance's mask, looked for inside its box first: where the box
    (a pixel wider) holds all of the mask's pixels, as a segmenter's box mostly does, only the
    box is scanned, not the whole frame."""
    h, w = inst.mask.shape
    x0, y0, x1, y1 = inst.box_xyxy
    bx0, by0 = max(0, int(x0) - 1), max(0, int(y0) - 1)
    bx1, by1 = min(w, int(np.ceil(x1)) + 1), min(h, int(np.ceil(y1)) + 1)
    box = inst.mask[by0:by1, bx0:bx1]
    if bx1 <= bx0 or by1 <= by0 or np.count_nonzero(box) != inst.area:
        return _window(inst.mask, margin)
    return _window(box, margin, offset=(by0, bx0), shape=(h, w))


def _window(
    mask: np.ndarray,
    margin: int,
    *,
    offset: tuple[int, int] = (0, 0),
    shape: tuple[int, int] | None = None,
) -> tuple[int, int, int, int]:
    """(y0, y1, x0, x1): the (h, w) bool mask's bounding box grown by ``margin`` pixels, clipped
    to the image; for a mask that is the window of an image of ``shape`` at ``offset`` (row,
    column), in that image's pixels."""
    import cv2

    x, y, bw, bh = cv2.boundingRect(np.ascontiguousarray(mask).view(np.uint8))
    h, w = mask.shape if shape is None else shape
    y, x = y + offset[0], x + offset[1]
    return max(0, y - margin), min(h, y + bh + margin), max(0, x - margin), min(w, x + bw + margin)


def _leftover_fruits(
    tried: list[_Tried],
    candidates: list[Candidate],
    depth,
    intrinsics,
    cfg: RGBDConfig,
    rng,
    chroma: np.ndarray | None,
) -> list[Candidate]:
    """The fruits in what the fruits found left of their instances' masks (a fruit mostly hidden
    behind another, merged into its instance by the 2D segmenter; see
    :func:`pomona.rgbd.separate.leftovers`), grown like the others into pixels no fruit holds.

    Args:
        tried: each instance that had depth.
        candidates: the fruits found (grown).
    """
    taken = np.zeros(np.shape(depth), bool)
    for c in candidates:
        _view(taken, c.window)[c.mask] = True
    extra = []
    for win, cam, mask, fr, inst in tried:
        left = mask & ~_view(taken, win)
        for region, sel in leftovers(fr, left, cam, cfg.leftovers, cfg.sizing.prior):
            sub = fr.subset(sel)
            parts = separate_fruits(
                sub,
                region,
                cam,
                cfg.separate,
                cfg.sizing.sphere,
                rng,
                _view_or_none(chroma, win),
                instance=mask,
            )
            extra += [Candidate(win, m, inst, sub.points_cam[g]) for m, g in parts]
    if cfg.grow.enabled and extra:
        extra = grow_masks(
            extra,
            depth,
            intrinsics,
            cfg.grow,
            cfg.sizing.sphere,
            rng,
            occupied=taken,
            chroma=chroma,
        )
    return extra


def _fit_sizing(cfg: RGBDConfig, noise: float | None) -> SizingConfig:
    """The sizing options the frame's fruits are measured with: ``cfg.sizing``, its spheres'
    inlier distance raised to ``inlier_noise_sigmas`` times the depth ``noise`` where that is
    more. (Only the measurement's: the mask growing and sphere splits keep the tighter one,
    which keeps leaves and neighbours out of the masks; on the benchmark a wider one there
    made the stereo set's masks, and so its sizes, worse.)"""
    wide = cfg.inlier_noise_sigmas * noise if noise is not None else 0.0
    if wide <= cfg.sizing.ransac_max_distance:
        return cfg.sizing
    return dataclasses.replace(cfg.sizing, ransac_max_distance=wide)


def process_frame(
    color: np.ndarray,
    depth_m: np.ndarray,
    intrinsics: CameraIntrinsics,
    *,
    config: RGBDConfig | None = None,
    segmenter: Segmenter | None = None,
    name: str = "frame",
    rng: RngLike = None,
) -> FrameResult:
    """Find, locate and size the fruits of one RGB-D frame.

    Args:
        color: (H, W, 3) uint8 RGB.
        depth_m: (H, W) float depth registered to ``color``, metres (0 = missing).
        intrinsics: of the colour image.

    Raises:
        InputError: images that do not fit the intrinsics, or too little memory for the frame.
    """
    try:
        return _process_frame(color, depth_m, intrinsics, config, segmenter, name, rng)
    except MemoryError:
        raise InputError(
            f"frame {name}: not enough memory to process it ({intrinsics.width}x"
            f"{intrinsics.height}); free memory, or give smaller images"
        ) from None


def _process_frame(color, depth_m, intrinsics, config, segmenter, name, rng) -> FrameResult:
    """:func:`process_frame`."""
    cfg = config or RGBDConfig()
    rng = as_rng(rng)
    intrinsics.check_image(np.shape(color), "colour image")
    intrinsics.check_image(np.shape(depth_m), "depth image")
    seg = segmenter or make_segmenter(cfg.segmenter, **cfg.segmenter_options)
    depth = np.asarray(depth_m, dtype=float)
    t = {"segment": 0.0, "frustum": 0.0, "cluster": 0.0, "fit": 0.0}

    t0 = time.perf_counter()
    instances = [i for i in seg.segment(color, depth) if i.area >= cfg.min_mask_px]
    t["segment"] = time.perf_counter() - t0

    # The colours tell touching fruits apart (incomplete masks may hold two) and say which
    # pieces beyond a leaf a mask grows into.
    wanted = cfg.grow.enabled or cfg.separate.sphere_split
    chroma = ab_channels(color) if wanted and not masks_complete(seg) else None
    found = _separate_instances(instances, depth, intrinsics, cfg, rng, chroma, t)

    t0 = time.perf_counter()
    noise = noise_sigma(np.concatenate(found.diffs)) if found.diffs else None
    candidates = found.candidates
    # Masks that may stop short of their fruit's pieces beyond a leaf grow into those that look
    # like the fruit.
    if cfg.grow.enabled:
        candidates = grow_masks(
            candidates, depth, intrinsics, cfg.grow, cfg.sizing.sphere, rng, chroma=chroma
        )
    candidates += _leftover_fruits(found.tried, candidates, depth, intrinsics, cfg, rng, chroma)
    if cfg.pointnet:  # the learned 3D stage: which of each candidate's points are fruit
        from pomona.pointnet.stage import filter_candidates, fuse_boxes

        candidates, boxes = filter_candidates(
            cfg.pointnet, candidates, color, depth, intrinsics, rng
        )
    fruits = _measure(candidates, color, depth, intrinsics, _fit_sizing(cfg, noise), rng, name)
    if cfg.pointnet:
        fruits = fuse_boxes(fruits, boxes)
    fruits = dedupe_fruits(fruits, cfg.duplicate_fraction)
    fruits, outside = _in_size_range(fruits, cfg.sizing.prior, name)
    shrunk = shrink_to_population(
        [f.estimate for f in fruits], cfg.sizing, points=[f.points for f in fruits]
    )
    shrunk = state_disagreement(shrunk, cfg.sizing)
    shrunk = state_mask_edge(shrunk, intrinsics.fx, cfg.sizing)
    shrunk = state_tall_doubt(shrunk, intrinsics.fx, cfg.sizing)
    fruits = [dataclasses.replace(f, estimate=e) for f, e in zip(fruits, shrunk, strict=True)]
    t["fit"] = time.perf_counter() - t0 + found.t_noise
    warnings = check_frame(
        [(_view(i.mask, w), w) for i in instances for w in [_instance_window(i, 0)]],
        fruits,
        color,
        depth,
        intrinsics,
        prior=cfg.sizing.prior,
        out_of_range=outside,
        z_range=cfg.z_range,
        min_points=cfg.min_points,
        color_segmenter="color" in cfg.segmenter,
        config=cfg.plausibility,
    )
    for w in warnings:
        log.info("%s: %s", name, w.message)
    return FrameResult(name, tuple(fruits), t, len(instances), found.n_no_depth, noise, warnings)


def _in_size_range(fruits: list[FruitDetection], prior, name: str):
    """(the fruits whose diameter the size ``prior`` admits, the diameters of those it does not,
    metres): a fruit measured outside the range is left out (and said), never set to its edge."""
    kept, outside = [], []
    for f in fruits:
        if prior.min_diameter <= f.estimate.diameter <= prior.max_diameter:
            kept.append(f)
        else:
            outside.append(f.estimate.diameter)
    if outside:
        log.info("%s: %d fruit(s) measured outside the size range, left out", name, len(outside))
    return kept, outside


class _Tried(NamedTuple):
    """An instance that had depth: its window (y0, y1, x0, x1), the window's camera, its mask
    in the window and its frustum (for the leftovers)."""

    window: tuple[int, int, int, int]
    camera: CameraIntrinsics
    mask: np.ndarray
    frustum: Frustum
    instance: Instance


@dataclass
class _Separated:
    """What :func:`_separate_instances` found: the fruit candidates, the instances that had
    depth, how many had too little, the depth's second differences on the instances (its
    noise, which the sizing's spheres are fitted for) and the time they took, seconds."""

    candidates: list[Candidate]
    tried: list[_Tried]
    n_no_depth: int
    diffs: list[np.ndarray]
    t_noise: float


def _separate_instances(instances, depth, intrinsics, cfg: RGBDConfig, rng, chroma, t: dict):
    """Each instance's frustum separated into fruit candidates (:class:`_Separated`); adds the
    frustum and separation times to ``t``."""
    # Each instance is processed in a window around it (its box and a margin for the edge
    # probes) with the window's camera: the same 3D points, a fraction of the pixels.
    out = _Separated([], [], 0, [], 0.0)
    for inst in instances:
        win = _instance_window(inst, _WINDOW_MARGIN_PX)
        cam = _camera(intrinsics, win)
        mask = _view(inst.mask, win)
        t0 = time.perf_counter()
        out.diffs.append(second_differences(_view(depth, win), mask))
        out.t_noise += time.perf_counter() - t0
        t0 = time.perf_counter()
        fr = frustum_points(_view(depth, win), cam, mask, z_range=cfg.z_range)
        t["frustum"] += time.perf_counter() - t0
        if len(fr.points_cam) < cfg.min_points:
            out.n_no_depth += 1
            continue
        t0 = time.perf_counter()
        parts = separate_fruits(
            fr, mask, cam, cfg.separate, cfg.sizing.sphere, rng, _view_or_none(chroma, win)
        )
        t["cluster"] += time.perf_counter() - t0
        out.candidates += [Candidate(win, m, inst, fr.points_cam[g]) for m, g in parts]
        out.tried.append(_Tried(win, cam, mask, fr, inst))
    return out


def _measure(
    candidates: list[Candidate], color, depth, intrinsics, sizing: SizingConfig, rng, name: str
) -> list[FruitDetection]:
    """The detections of the candidates the sizing could measure (each sized with the others'
    pixels as occluders), in order."""
    h, w = depth.shape
    all_masks = np.zeros(np.shape(depth), np.int32)
    for k, c in enumerate(candidates, start=1):
        view = _view(all_masks, c.window)
        view[c.mask & (view == 0)] = k
    fruits = []
    for k, c in enumerate(candidates, start=1):
        win, m = c.window, c.mask
        others = _view(all_masks, win)
        try:
            est = measure_fruit_rgbd(
                m,
                _view(depth, win),
                _camera(intrinsics, win),
                c.points,
                occupied=(others > 0) & (others != k),
                color=_view(color, win),
                config=sizing,
                sphere=reusable_sphere(c, sizing),
                rng=rng,
            )
        except PomonaError as exc:
            log.debug("%s: instance skipped: %s", name, exc)
            continue
        if est is None:
            continue
        inst = c.instance
        score = float(inst.score * (0.5 + 0.5 * est.confidence))
        fruits.append(
            FruitDetection(
                m.copy(), win, (h, w), mask_box(m, win), score, inst.label, est, c.points
            )
        )
    return fruits


# --- sequences -------------------------------------------------------------------------------


def fruit_records(result: FrameResult) -> list[FruitRecord]:
    """The records of one frame's fruits (:class:`pomona.records.FruitRecord`), ids from 1."""
    from pomona.io.coco import encode_rle

    return [
        make_record(
            center=f.estimate.center,
            center_std=f.estimate.center_std,
            diameter=f.estimate.diameter,
            diameter_std=f.estimate.diameter_std,
            method=f.estimate.method,
            score=f.score,
            id=k,
            frame=result.name,
            label=f.label,
            confidence=f.estimate.confidence,
            box_xyxy=f.box_xyxy,
            mask_rle=encode_rle(f.mask),
            n_points=f.estimate.n_points,
            visible_fraction=f.estimate.visible_fraction,
            diameter_shared_std=f.estimate.diameter_shared_std,
        )
        for k, f in enumerate(result.fruits, start=1)
    ]
