"""The video road: a phone video (or an image folder) of one tree in; every fruit counted once,
located in 3D, sized and graded out.

Stages, each a module of :mod:`pomona.video` with its own settings (composed here in
:class:`VideoConfig`)::

    frames in -> keyframes -> fruit masks -> SfM (pycolmap) -> scale and world frame (ArUco)
      -> instances joined across keyframes -> each fruit's size from its outlines (+ dense points)
      [-> a segmenter's instances cut along the sized fruits' outlines, joined and sized again]
      -> records (one per fruit, a fruit found twice once), counts per EU class

Reruns: the keyframes, each keyframe's masks and the SfM model are stored under ``OUT`` with a
key of everything that decides them (the input's content digest, the settings); a rerun reuses
each whose key is unchanged (:mod:`pomona.io.stage_cache`) and recomputes the rest.
"""

from __future__ import annotations

import logging
import math
import os
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, replace
from pathlib import Path

import cv2
import numpy as np

from pomona.camera import CameraIntrinsics
from pomona.errors import FitError, InputError
from pomona.fit.spheroid import spheroid_residuals
from pomona.io.coco import decode_rle, encode_rle
from pomona.io.rgbd import write_color_png
from pomona.io.stage_cache import file_digest, key_digest, load_stage, store_stage
from pomona.pipelines.video_config import (
    SEGMENTER_CONTAINMENT,
    SEGMENTER_UNSIZED_VIEWS,
    VideoConfig,
)
from pomona.records import FruitRecord, make_record, size_confidence
from pomona.segment2d import Instance, make_segmenter
from pomona.video.associate import (
    AssociateConfig,
    FruitTrack,
    View,
    associate,
    outline_observations,
    outline_parts,
    projected_disc,
    share_in_disc,
)
from pomona.video.ball import BallConfig, ball_scale, detect_ball, instances_without_ball
from pomona.video.calibrate import camera_from_markers
from pomona.video.crops import ColorPatches, CropInstance
from pomona.video.dense import (
    DenseConfig,
    DenseView,
    agreeing_points,
    dense_fruit_cloud,
    depth_range_from_points,
)
from pomona.video.frames import FrameSource, camera_guess, open_frames, read_rgb
from pomona.video.keyframes import every_nth, select_keyframes
from pomona.video.outline import fit_outline_sphere
from pomona.video.pairs import split_pairs
from pomona.video.resplit import (
    split_by_circles,
    split_by_spheres,
)
from pomona.video.result import Keyframes, VideoResult
from pomona.video.scale import (
    ScaleConfig,
    ScaleResult,
    apply_scale,
    combine_scales,
    detect_markers,
    marker_scale,
)
from pomona.video.sfm import Reconstruction, load_reconstruction, reconstruct
from pomona.video.undistort import undistorter
from pomona.video.working import (
    full_size_instances,
    resize_image,
    working_reconstruction,
    working_size,
)

log = logging.getLogger(__name__)

# The axis of a sphere fit (any axis: its polar and equatorial semi-axes are equal).
_UP = np.array([0.0, 0.0, 1.0])

_INTRINSICS_SOURCE = {
    "file": "file",
    "exif": "exif",
    "markers": "markers",
    "none": "self-calibrated",
}

#: ``progress(stage, done, total)``: called as each stage advances (``total`` None if unknown).
Progress = Callable[[str, int, "int | None"], None]

STAGES = ("keyframes", "masks", "sfm", "scale", "fruits", "write")


def _tick(progress: Progress | None, stage: str, done: int, total: int | None) -> None:
    if progress is not None:
        progress(stage, done, total)


# --- keyframes -------------------------------------------------------------------------------
def source_digest(source: FrameSource) -> str:
    """A digest of the frames' content: the video file's bytes, or every image file's."""
    if source.kind == "video":
        return file_digest(source.path)
    return key_digest([[p.name, file_digest(p)] for p in source.files])


def _keyframe_key(source: FrameSource, cfg: VideoConfig) -> dict:
    return {
        "source": source_digest(source),
        "rule": asdict(cfg.keyframes) if cfg.every_nth is None else {"every_nth": cfg.every_nth},
    }


def choose_keyframes(
    source: FrameSource, cfg: VideoConfig, out: Path, progress: Progress | None = None
) -> tuple[Keyframes, bool]:
    """The keyframes of ``source`` (reused from ``out`` when its frames and the rule are
    unchanged), their images written to ``out/keyframes/`` for a video. Returns them and whether
    they were reused."""
    key = _keyframe_key(source, cfg)
    stored = load_stage(out / "keyframes.json", key)
    if stored is not None and _keyframe_files_exist(stored, source, out):
        return _keyframes_from(stored, source, out), True
    if cfg.every_nth is not None:
        indices = every_nth(source.n_frames, cfg.every_nth)
        counts = {"rule": f"every {cfg.every_nth}th frame"}
    else:
        sel = select_keyframes(
            source, cfg.keyframes, lambda d, t: _tick(progress, "keyframes", d, t)
        )
        indices = sel.keyframe_indices
        counts = {"dark": sel.n_dark, "blurred": sel.n_blurred, "redundant": sel.n_redundant}
    if len(indices) < 3:
        raise InputError(
            f"{source.path}: only {len(indices)} keyframe(s) of {source.n_frames} frames "
            f"({counts}); a tree needs a video that walks past it, sharp and lit"
        )
    names = [source.names[i] for i in indices]
    if source.kind == "video":
        for fr in source.read(indices):
            write_color_png(out / "keyframes" / f"{fr.name}.png", fr.image)
    payload = {"indices": list(indices), "names": names, "counts": counts}
    store_stage(out / "keyframes.json", key, payload)
    return _keyframes_from(payload, source, out), False


def _keyframe_files_exist(stored: dict, source: FrameSource, out: Path) -> bool:
    if source.kind != "video":
        return True
    return all((out / "keyframes" / f"{n}.png").exists() for n in stored["names"])


def _keyframes_from(stored: dict, source: FrameSource, out: Path) -> Keyframes:
    idx = tuple(int(i) for i in stored["indices"])
    if source.kind == "video":
        image_dir, files = out / "keyframes", tuple(f"{n}.png" for n in stored["names"])
    else:
        image_dir, files = source.path, tuple(source.files[i].name for i in idx)
    digests = tuple(file_digest(image_dir / f) for f in files)
    return Keyframes(
        tuple(stored["names"]), idx, image_dir, files, source.n_frames, stored["counts"], digests
    )


# --- masks -----------------------------------------------------------------------------------
def instances_from_map(path: Path, shape: tuple[int, int]) -> tuple[Instance, ...]:
    """The instances of an id map (``path``: PNG, 0 = no fruit, one id per fruit) for an image
    of ``shape`` (H, W), each with score 1."""
    ids = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if ids is None:
        raise InputError(f"cannot read the instance map {path}")
    if ids.ndim != 2 or ids.shape != tuple(shape):
        raise InputError(
            f"instance map {path} is {ids.shape[::-1]} but its keyframe is {shape[::-1]}: "
            "one single-channel id image per frame, the frame's size"
        )
    return tuple(Instance.from_mask(ids == v, 1.0) for v in np.unique(ids) if v != 0)


def _working_short_px(cfg: VideoConfig) -> int | None:
    """The working resolution's shorter side (None: full frames; given maps are never
    resized)."""
    return None if cfg.masks_dir is not None else cfg.working_short_px


def _segmenter(cfg: VideoConfig):
    if cfg.segmenter == "maskrcnn":
        if cfg.weights is None:
            raise InputError("the maskrcnn segmenter needs --weights MODEL (.pt or .onnx)")
        opts = {} if cfg.min_score is None else {"score_threshold": cfg.min_score}
        return make_segmenter("maskrcnn", weights=cfg.weights, **opts)
    return make_segmenter(cfg.segmenter, seed=cfg.seed, **dict(cfg.segmenter_options))


def segment_keyframes(
    kf: Keyframes, cfg: VideoConfig, out: Path, progress: Progress | None = None
) -> tuple[dict[str, tuple[Instance, ...]], bool]:
    """Each keyframe's fruit instances (stored per keyframe in ``out/masks/``; a keyframe whose
    image and segmenter settings are unchanged is reused). Returns them and whether all were
    reused."""
    seg_key = {
        "segmenter": cfg.segmenter if cfg.masks_dir is None else "masks_dir",
        "weights": file_digest(cfg.weights) if cfg.weights else None,
        "min_score": cfg.min_score,
        "options": list(cfg.segmenter_options),
        "seed": cfg.seed,
        "working_short_px": _working_short_px(cfg),
    }
    segmenter, found, reused = None, {}, 0
    for k, (name, fname, digest) in enumerate(zip(kf.names, kf.files, kf.digests, strict=True)):
        path = kf.image_dir / fname
        key = {**seg_key, "image": digest}
        if cfg.masks_dir is not None:
            map_path = Path(cfg.masks_dir) / f"{name}.png"
            if not map_path.exists():
                raise InputError(f"no instance map for keyframe {name}: {map_path} is missing")
            key["map"] = file_digest(map_path)
        stored = load_stage(out / "masks" / f"{name}.json", key)
        if stored is not None:
            found[name] = tuple(
                CropInstance.from_mask(decode_rle(i["mask_rle"]), i["score"], i["label"])
                for i in stored["instances"]
            )
            reused += 1
        else:
            image = read_rgb(path)
            if cfg.masks_dir is not None:
                insts = instances_from_map(Path(cfg.masks_dir) / f"{name}.png", image.shape[:2])
            else:
                segmenter = segmenter or _segmenter(cfg)
                least = 0.0 if cfg.min_score is None else cfg.min_score
                size = working_size(image.shape[1], image.shape[0], cfg.working_short_px)
                image = resize_image(image, size)
                insts = [i for i in segmenter.segment(image) if i.score >= least]
            found[name] = tuple(CropInstance.from_mask(i.mask, i.score, i.label) for i in insts)
            rows = [
                {"mask_rle": encode_rle(i.mask), "score": i.score, "label": i.label} for i in insts
            ]
            store_stage(out / "masks" / f"{name}.json", key, {"instances": rows})
        _tick(progress, "masks", k + 1, len(kf.names))
    if not any(found.values()):
        raise InputError(
            f"no fruit found in any of the {len(kf.names)} keyframes by the "
            f"{cfg.segmenter!r} segmenter; try another segmenter or a trained model"
        )
    return found, reused == len(kf.names)


# --- orientation -----------------------------------------------------------------------------
def orient(
    kf: Keyframes,
    intrinsics: CameraIntrinsics | None,
    cfg: VideoConfig,
    out: Path,
    progress: Progress | None = None,
) -> tuple[Reconstruction, bool]:
    """The SfM model of the keyframes (reused from ``out/sfm/`` when the keyframe images, the
    intrinsics and the settings are unchanged). Returns it and whether it was reused."""
    key = {
        "images": [list(pair) for pair in zip(kf.files, kf.digests, strict=True)],
        "intrinsics": None if intrinsics is None else intrinsics.to_open3d_dict(),
        "sfm": asdict(cfg.sfm),
    }
    work = out / "sfm"
    if load_stage(work / "key.json", key) is not None and (work / "model").exists():
        try:
            return load_reconstruction(work / "model"), True
        except InputError:
            log.info("stored SfM model unreadable; reconstructing again")
    rec = reconstruct(
        kf.image_dir,
        list(kf.files),
        work,
        intrinsics,
        cfg.sfm,
        progress=lambda d, t, what: _tick(progress, "sfm", d, t),
    )
    rec.save(work / "model")
    store_stage(work / "key.json", key, {"registered": rec.n_registered})
    return rec, False


def find_scale(
    rec: Reconstruction,
    kf: Keyframes,
    cfg: ScaleConfig,
    ball: BallConfig | None = None,
    markers: dict[str, tuple] | None = None,
) -> tuple[ScaleResult, dict[str, tuple]]:
    """The metric scale and world frame from the ArUco markers seen in the keyframes (none when
    ``cfg.marker_side_m`` is None; ``markers``: detections made already, per image file) and
    the reference ball (none when ``ball.diameter_m`` is None), combined; and the marker
    detections per image file."""
    ball = ball or BallConfig()
    detections: dict[str, tuple] = {}
    balls: dict[str, tuple] = {}
    for f in kf.files:
        if f not in rec.cam_from_world:
            continue
        image = None
        if cfg.marker_side_m is not None:
            if markers is not None and f in markers:
                detections[f] = markers[f]
            else:
                image = read_rgb(kf.image_dir / f)
                detections[f] = detect_markers(image, cfg.dictionary, cfg.detection)
        if ball.diameter_m is not None:
            image = read_rgb(kf.image_dir / f) if image is None else image
            balls[f] = detect_ball(image, ball)
    by_ball, _ = ball_scale(rec, balls, ball)
    return combine_scales(marker_scale(rec, detections, cfg), by_ball), detections


# --- fruits ----------------------------------------------------------------------------------
def keyframe_views(rec, kf, instances, und) -> tuple[list[View], list[str]]:
    """The registered keyframes as :class:`View` (instances undistorted) and their image files."""
    views, files = [], []
    for name, f in zip(kf.names, kf.files, strict=True):
        if f not in rec.cam_from_world:
            continue
        insts = tuple(
            CropInstance.from_mask(m, i.score, i.label)
            for i in instances[name]
            if (m := und.mask(i.mask)).any()
        )
        views.append(View(name, rec.cam_from_world[f], rec.intrinsics, insts))
        files.append(f)
    return views, files


def snapping(cfg: VideoConfig) -> bool:
    """Whether the outline fit moves the outlines onto the keyframes' colour edges."""
    if cfg.outline.edges is None:
        return False
    return cfg.snap_edges if cfg.snap_edges is not None else cfg.masks_dir is None


def keyframe_colors(views: list[View], images, pad: int) -> dict:
    """Each view's keyframe colour kept ``pad`` pixels round its instances' boxes
    (:class:`~pomona.video.crops.ColorPatches`), by view name (``images``: each view's
    (H, W, 3) uint8 RGB keyframe, undistorted like its masks, in the views' order; taken one at
    a time)."""
    return {
        v.name: ColorPatches.around(img, v.instances, pad)
        for v, img in zip(views, images, strict=True)
    }


def dense_cloud(world: Reconstruction, views, files, kf: Keyframes, und, dense: DenseConfig):
    """The fused masked dense cloud of the fruits (:func:`pomona.video.dense.dense_fruit_cloud`)
    over the registered keyframes, the depth range from the sparse points when the settings give
    none; None when it finds nothing."""
    dviews = []
    for v, f in zip(views, files, strict=True):
        ids = np.zeros((v.intrinsics.height, v.intrinsics.width), np.int32)
        for j, inst in enumerate(v.instances, start=1):
            ids[inst.mask & (ids == 0)] = j
        img = und.image(read_rgb(kf.image_dir / f))
        dviews.append(DenseView(v.name, img, v.cam_from_world, v.intrinsics, ids > 0, ids))
    try:
        if dense.depth_range_m is None and len(world.points):
            dense = replace(dense, depth_range_m=depth_range_from_points(world.points, dviews))
        return dense_fruit_cloud(dviews, dense), dviews
    except (InputError, FitError) as exc:
        log.warning("dense matching gave no points (%s); sizing from outlines only", exc)
        return None, dviews


def _track_points(track: FruitTrack, cloud, views: list[View], least: int):
    """The dense points of the track's fruit and their sigmas: those whose pixel in the view
    that measured them lies in the track's instance there, in the views as they are now (the
    circle split and the resplit cut and renumber instances after the cloud was made: the
    cloud's instance ids name the masks it was matched under, not these); None, None below
    ``least`` points."""
    if cloud is None or not len(cloud):
        return None, None
    keep = np.zeros(len(cloud), bool)
    for v, i in track.members:
        sel = np.flatnonzero(cloud.labels[:, 0] == v)
        if not len(sel):
            continue
        view = views[v]
        xc = cloud.points[sel] @ view.cam_from_world[:, :3].T + view.cam_from_world[:, 3]
        front = xc[:, 2] > 0
        uv = np.rint(view.intrinsics.project(xc[front])).astype(np.int64)
        keep[sel[front][view.instances[i].covers(uv)]] = True
    if keep.sum() < least:
        return None, None
    return cloud.points[keep], cloud.sigma[keep]


def _with_points(fit, d_std, obs, outline, pts, sig, dense: DenseConfig, t, views, edge_px):
    """The outline fit ``fit`` (stated diameter std ``d_std``, metres) refined with the fruit's
    dense points that agree with its surface, weighted by their sigmas as measured there
    (:func:`~pomona.video.dense.agreeing_points`), or None to keep ``fit``: too few agree, the
    fit with them fails, or it moves the diameter further than the information the points add
    allows (``dense.refine_sigmas`` times ``sqrt(d_std^2 - refined std^2)``, the spread of the
    difference of two nested estimates that agree: then the points are a neighbour's, a leaf's, or SGBM's pull inside
    the outline, not this fruit's surface). Returns the fit and its stated stds."""
    bias = outline.spheroid_bias if fit.model == "spheroid" else outline.sphere_bias
    semi = fit.radius / bias if fit.model == "spheroid" else fit.sphere_radius
    axis = _UP if fit.axis is None else fit.axis
    res = spheroid_residuals(pts, fit.center, axis, semi, fit.aspect * semi)
    agree, measured = agreeing_points(res, sig, dense.gate_sigmas)
    if agree.sum() < dense.fruit_min_points:
        return None
    try:
        refined = fit_outline_sphere(obs, outline, points=pts[agree], point_sigma=measured)
    except (InputError, FitError) as exc:
        log.debug("fruit with %d views: the fit with its points failed (%s)", len(t.members), exc)
        return None
    r_std, c_std = _with_mask_edge(refined, t, views, edge_px)
    gained = math.sqrt(max(d_std**2 - r_std**2, 0.0))
    if abs(refined.diameter - fit.diameter) > dense.refine_sigmas * gained:
        return None
    return refined, r_std, c_std


def dense_sizes(records, kept, views, tracks, cloud, cfg: VideoConfig, metric: bool, progress=None):
    """The counted fruits (``records`` of ``kept``) sized again with their dense points
    (:func:`_with_points`) where those agree; the others as given. Returns the records."""
    sized = _fit_tracks(kept, views, tracks, cloud, cfg, _size_range(cfg, metric), None, progress)
    return [
        r if found is None or not found[0].n_points else _track_record(found, t, views, r.id)
        for r, t, found in zip(records, kept, sized, strict=True)
    ]


def point_observations(rec: Reconstruction, files: list[str], views: list[View]) -> list:
    """Per view, per instance, the indices of the SfM points observed inside its mask (the
    observations undistorted onto the pinhole image the masks are in)."""
    c = rec.intrinsics
    out = []
    for f, v in zip(files, views, strict=True):
        xn = rec.undistort(rec.observations[f])
        u = np.round(c.fx * xn[:, 0] + c.cx).astype(int)
        w = np.round(c.fy * xn[:, 1] + c.cy).astype(int)
        ok = (u >= 0) & (u < c.width) & (w >= 0) & (w < c.height)
        idx, u, w = rec.point_index[f][ok], u[ok], w[ok]
        out.append([idx[inst.mask[w, u]] for inst in v.instances])
    return out


def _edge_px(cfg: VideoConfig) -> float:
    if cfg.mask_edge_px is not None:
        return cfg.mask_edge_px
    if cfg.masks_dir is not None:
        return 0.0
    return 0.75 if snapping(cfg) else 1.0


def outline_config(cfg: VideoConfig):
    """The outline fit's settings with the mask-bleed cut and the misfit reference a
    segmenter's masks need."""
    out = cfg.outline
    segmenter = cfg.masks_dir is None
    bleed = cfg.mask_bleed_px if cfg.mask_bleed_px is not None else (3.0 if segmenter else None)
    if out.bleed_px is None and bleed is not None:
        out = replace(out, bleed_px=bleed)
    misfit = cfg.mask_misfit_px if cfg.mask_misfit_px is not None else (0.7 if segmenter else None)
    if not snapping(cfg):
        out = replace(out, edges=None)
    return out if misfit is None else replace(out, misfit_ref_px=misfit)


def associate_config(cfg: VideoConfig) -> AssociateConfig:
    """The association's settings with the containment a segmenter's masks need."""
    share = cfg.mask_containment
    if share is None and cfg.masks_dir is None:
        share = SEGMENTER_CONTAINMENT
    return cfg.associate if share is None else replace(cfg.associate, containment=share)


def _with_mask_edge(fit, track: FruitTrack, views: list[View], edge_px: float):
    """The fit's diameter and centre stds with a mask-edge error shared by its views: the size
    moves by ``2 * edge_px`` pixels at the fruit's median depth over its views, the centre by
    half that in each coordinate."""
    if edge_px <= 0:
        return fit.diameter_std, fit.center_std
    edge = edge_px * _metres_per_px(fit.center, track, views)
    return float(np.hypot(fit.diameter_std, 2 * edge)), np.hypot(fit.center_std, edge)


def _metres_per_px(center: np.ndarray, track: FruitTrack, views: list[View]) -> float:
    """Metres a pixel spans at the median depth of ``center`` (world, metres) over the track's
    views."""
    depth = np.median(
        [
            (views[v].cam_from_world[:, :3] @ center + views[v].cam_from_world[:, 3])[2]
            for v, _ in track.members
        ]
    )
    return float(depth / views[track.members[0][0]].intrinsics.fx)


def _fit_sized(
    t, views, tracks, cloud, cfg: VideoConfig, outline, edge_px, size_range, parts, colors=None
):
    """The track's outline fit with its stated stds, or None when it fails, lies outside
    ``size_range`` (metres) or is more uncertain than ``cfg.max_relative_std`` (``parts``: its
    :func:`~pomona.video.associate.outline_parts`, or None; ``colors``: the views' colour for
    the edge snap, by name, or None). With ``cloud`` the fruit so found is refined with its
    dense points where they agree with it (:func:`_with_points`): which tracks are fruits is
    the outlines' decision alone."""
    obs = outline_observations(t, views, tracks, parts, colors)
    try:
        fit = fit_outline_sphere(obs, outline)
    except (InputError, FitError) as exc:
        log.debug("fruit with %d views not sized: %s", len(t.members), exc)
        return None
    d_std, c_std = _with_mask_edge(fit, t, views, edge_px)
    lo, hi = size_range
    if not lo <= fit.diameter <= hi or d_std > cfg.max_relative_std * fit.diameter:
        return None
    if cloud is not None:
        dense = cfg.dense or DenseConfig()
        pts, sig = _track_points(t, cloud, views, dense.fruit_min_points)
        better = None
        if pts is not None:
            better = _with_points(fit, d_std, obs, outline, pts, sig, dense, t, views, edge_px)
        if better is not None and lo <= better[0].diameter <= hi:
            fit, d_std, c_std = better
    if cfg.spheroid_doubt and fit.aspect > 1.0:
        d_sphere = 2.0 * fit.sphere_radius * outline.sphere_bias
        d_std = float(np.hypot(d_std, d_sphere - fit.diameter))
    return fit, d_std, c_std


def _fit_tracks(
    multi, views, tracks, cloud, cfg: VideoConfig, size_range, fits, progress, colors=None
):
    """:func:`_fit_sized` of each track of ``multi``, those not in ``fits`` (when given) on
    ``cfg.fit_threads`` threads (each fit is one track's alone: the same results in any
    order), and ``fits`` updated with them."""
    outline, edge_px = outline_config(cfg), _edge_px(cfg)
    keys, todo = [], {}
    for k, t in enumerate(multi):
        key, parts = ("track", k), None
        if fits is not None:
            parts = outline_parts(t, views, tracks)
            key = (t.members, tuple((v, *map(id, own), -1, *map(id, occ)) for v, own, occ in parts))
        keys.append(key)
        if fits is None or key not in fits:
            todo[key] = (t, parts)

    def fit(item):
        t, parts = item
        return _fit_sized(t, views, tracks, cloud, cfg, outline, edge_px, size_range, parts, colors)

    done = {}
    n = cfg.fit_threads if cfg.fit_threads > 0 else len(os.sched_getaffinity(0))
    with ThreadPoolExecutor(max(1, min(n, len(todo)))) as pool:
        for k, (key, found) in enumerate(zip(todo, pool.map(fit, todo.values()), strict=True)):
            done[key] = found
            _tick(progress, "fruits", k + 1, len(todo))
    if fits is not None:
        # the parts kept alive with their fit: their ids stay theirs
        fits.update({key: (found, todo[key][1]) for key, found in done.items()})
    return [done[key] if key in done else fits[key][0] for key in keys]


def measure_tracks(
    views: list[View],
    tracks: tuple[FruitTrack, ...],
    cloud,
    cfg: VideoConfig,
    metric: bool,
    progress: Progress | None = None,
    fits: dict | None = None,
) -> tuple[list[FruitRecord], list[FruitTrack], int]:
    """One record per track seen in ``cfg.min_views`` keyframes or more (counted
    ``cfg.min_view_separation_deg`` apart: :func:`distinct_views`), sized from its
    outlines (and its dense points) within ``cfg.max_relative_std``. Returns the records, their
    tracks and how many of the tracks were not sized (too few views, a failed fit, too
    uncertain, or outside the diameter range). ``fits``: sizes found already, by what each
    depends on (:func:`pomona.video.associate.outline_parts`; kept by the caller across
    passes: a track whose instances and occluders are the same objects is not fitted again).
    Without a metric scale (``metric`` False) sizes are in model units and no size range
    applies."""
    records, kept = [], []
    multi = [t for t in tracks if t.multi_view]
    seen = [distinct_views(t, views, np.radians(cfg.min_view_separation_deg)) for t in multi]
    unsized = sum(n < cfg.min_views for n in seen)
    multi = [t for t, n in zip(multi, seen, strict=True) if n >= cfg.min_views]
    sized = _fit_tracks(multi, views, tracks, cloud, cfg, _size_range(cfg, metric), fits, progress)
    for t, found in zip(multi, sized, strict=True):
        if found is None:
            unsized += 1
            continue
        records.append(_track_record(found, t, views, len(records) + 1))
        kept.append(t)
    return records, kept, unsized


def distinct_views(t: FruitTrack, views: list[View], separation: float) -> int:
    """How many of track ``t``'s views are at least ``separation`` radians apart as seen from
    its centre (``t.center``): in view order, a view counts when the direction to its camera
    is that far from each counted view's. ``separation`` 0: every view counts."""
    if separation <= 0:
        return t.n_views
    dirs = _view_dirs(t.center, t, views)
    cos_max, kept = np.cos(separation), []
    for d in dirs:
        if all(d @ k <= cos_max for k in kept):
            kept.append(d)
    return len(kept)


def view_span(center: np.ndarray, t: FruitTrack, views: list[View]) -> float:
    """The widest angle (radians) between two of track ``t``'s cameras as seen from
    ``center`` (3,), metres."""
    dirs = _view_dirs(center, t, views)
    return float(np.arccos(np.clip((dirs @ dirs.T).min(), -1.0, 1.0)))


def _view_dirs(center: np.ndarray, t: FruitTrack, views: list[View]) -> np.ndarray:
    """(n, 3) unit directions from ``center`` to track ``t``'s cameras, in view order."""
    dirs = np.array([views[v].eye for v in t.views]) - center
    return dirs / np.maximum(np.linalg.norm(dirs, axis=1, keepdims=True), 1e-12)


def _size_range(cfg: VideoConfig, metric: bool) -> tuple[float, float]:
    """The diameters (metres) a fruit may have: ``cfg.diameter_range_mm``, or any without a
    metric scale."""
    return tuple(v / 1000 for v in cfg.diameter_range_mm) if metric else (0.0, np.inf)


def _track_record(found, t: FruitTrack, views: list[View], n: int) -> FruitRecord:
    """The fruit record of track ``t`` sized by ``found`` (:func:`_fit_sized`'s fit and stated
    stds), numbered ``n``."""
    fit, d_std, c_std = found
    scores = [views[v].instances[i].score for v, i in t.members]
    return make_record(
        center=fit.center,
        center_std=c_std,
        diameter=fit.diameter,
        diameter_std=d_std,
        method="outline+points" if fit.n_points else "outline",
        score=float(np.mean(scores)),
        id=n,
        label=views[t.members[0][0]].instances[t.members[0][1]].label,
        n_points=fit.n_boundary_px + fit.n_points,
        track=n,
        views=fit.n_views,
        reference="world",
        seen_in=tuple(views[v].name for v, _ in t.members),
    )


def snapped_sizes(
    records: list[FruitRecord],
    kept: list[FruitTrack],
    views: list[View],
    tracks: tuple[FruitTrack, ...],
    cloud,
    cfg: VideoConfig,
    metric: bool,
    colors: dict,
    progress: Progress | None = None,
) -> tuple[list[FruitRecord], int]:
    """The counted fruits (``records`` of ``kept``, the tracks among all ``tracks``) sized again
    on their outlines snapped to the colour edges (``colors``: :func:`keyframe_colors`).

    Which tracks are fruits is decided before, on the masks' own outlines: the snap only sizes.
    A fruit keeps its unsnapped size where the snapped fit fails, leaves the diameter range,
    is too uncertain (:func:`_fit_sized`'s checks), or moves the fruit's image radius by more
    than the snap's own reach (``outline.edges.search_px`` at the fruit's median depth): the
    snap moves no outline point farther, so such a fit is another solution of the outline fit
    (another share of the outline taken as limb or as a merged neighbour), not the edge's
    correction. Returns the records, numbered as given, and how many kept their unsnapped
    size."""
    sized = _fit_tracks(
        kept, views, tracks, cloud, cfg, _size_range(cfg, metric), None, progress, colors
    )
    reach = outline_config(cfg).edges.search_px
    out, n_kept = [], 0
    for r, t, found in zip(records, kept, sized, strict=True):
        moved = np.inf if found is None else 0.5 * abs(found[0].diameter - r.diameter)
        if moved > reach * _metres_per_px(r.center, t, views):
            out.append(r)
            n_kept += 1
        else:
            out.append(_track_record(found, t, views, r.id))
    return out, n_kept


def size_outlier_doubt(records: list[FruitRecord], cfg: VideoConfig) -> list[FruitRecord]:
    """The records with the stds of sizes far from the others' widened: a diameter more than
    ``cfg.outlier_spreads`` spreads (1.4826 x the median absolute deviation of the records'
    diameters) from their median takes the excess in quadrature. Unchanged with fewer than
    ``cfg.outlier_min_fruits`` records or ``cfg.outlier_spreads`` None."""
    if cfg.outlier_spreads is None or len(records) < cfg.outlier_min_fruits:
        return records
    d = np.array([r.diameter for r in records])
    mid = np.median(d)
    spread = 1.4826 * np.median(np.abs(d - mid))
    excess = np.maximum(np.abs(d - mid) - cfg.outlier_spreads * spread, 0.0)
    return [_with_doubt(r, e) if e > 0 else r for r, e in zip(records, excess, strict=True)]


def _with_doubt(r: FruitRecord, doubt: float) -> FruitRecord:
    """``r`` with ``doubt`` (metres) added to its diameter std in quadrature (and the size
    confidence that follows from it)."""
    std = float(np.hypot(r.diameter_std, doubt))
    return replace(r, diameter_std=std, confidence=size_confidence(std, r.diameter))


def drop_duplicates(
    records: list[FruitRecord], tracks: list[FruitTrack], frac: float
) -> tuple[list[FruitRecord], list[FruitTrack], int]:
    """The records (and their tracks) less those whose centre lies within ``frac`` of the sum of
    the radii of a record seen in more keyframes (or as often and more certain); the rest
    numbered again. Returns them and how many were dropped."""
    order = sorted(range(len(records)), key=lambda k: (-records[k].views, records[k].diameter_std))
    keep: list[int] = []
    for k in order:
        a = records[k]
        if all(
            np.linalg.norm(a.center - records[j].center)
            >= frac * 0.5 * (a.diameter + records[j].diameter)
            for j in keep
        ):
            keep.append(k)
    keep.sort()
    out = [replace(records[k], id=n + 1, track=n + 1) for n, k in enumerate(keep)]
    return out, [tracks[k] for k in keep], len(records) - len(keep)


def drop_pieces(
    records: list[FruitRecord], tracks: list[FruitTrack], views: list[View], cfg: VideoConfig
) -> tuple[list[FruitRecord], list[FruitTrack], int]:
    """The records (and their tracks) less those each of whose instances lies inside the
    projected disc of another counted fruit (:func:`inside_counted`, with the association's
    containment and disc pad, each fruit's stated std with the outlier doubt of a segmenter's
    masks, :func:`size_outlier_doubt`; ``cfg.drop_pieces``). The least seen, then the least certain
    (relative diameter std), are judged first, against the fruits still counted, so of two
    tracks of one fruit one stays (without ``views`` none is judged). The rest numbered again.
    Returns them and how many were dropped."""
    if not cfg.drop_pieces or len(records) < 2 or not views:
        return list(records), list(tracks), 0
    acfg = associate_config(cfg)
    judged = size_outlier_doubt(records, cfg) if cfg.masks_dir is None else records
    order = sorted(
        range(len(records)),
        key=lambda k: (records[k].views, -records[k].diameter_std / records[k].diameter),
    )
    alive = set(range(len(records)))
    for k in order:
        if inside_counted(tracks[k], views, [judged[j] for j in alive if j != k], acfg):
            alive.discard(k)
    keep = sorted(alive)
    out = [replace(records[k], id=n + 1, track=n + 1) for n, k in enumerate(keep)]
    return out, [tracks[k] for k in keep], len(records) - len(keep)


def inside_counted(
    t: FruitTrack, views: list[View], others: list[FruitRecord], acfg: AssociateConfig
) -> bool:
    """Whether every instance of track ``t`` lies inside the projected disc of one of the
    fruits ``others`` in its view, in the association's sense: at least ``acfg.containment``
    of its pixels within the disc widened to ``acfg.disc_pad[0] * radius + acfg.disc_pad[1]``
    pixels, the disc the fruit's diameter less its stated std (``diameter_std``) projects: the
    silhouette its size vouches for. A track with no instance is inside none."""
    if not t.members:
        return False
    for v, i in t.members:
        px = _pixels(views[v].instances[i]).astype(float)
        if not any(
            _share_in_disc(px, views[v], r, acfg.disc_pad) >= acfg.containment for r in others
        ):
            return False
    return True


def _pixels(inst) -> np.ndarray:
    """(N, 2) int ``(u, v)``: the pixels of instance ``inst``, from its box."""
    x0, y0, x1, y1 = (int(b) for b in inst.box_xyxy)
    u, v = np.meshgrid(np.arange(x0, x1), np.arange(y0, y1))
    uv = np.stack([u.ravel(), v.ravel()], axis=1)
    return uv[inst.covers(uv)]


def _share_in_disc(px: np.ndarray, view: View, r: FruitRecord, pad) -> float:
    """The share of the pixels ``px`` ((N, 2) u, v) within the projected disc of fruit ``r``
    at its diameter less its stated std, in ``view``, widened by ``pad``; 0 when the fruit is
    not wholly in front of the view."""
    disc = projected_disc(view, r.center, 0.5 * max(r.diameter - r.diameter_std, 0.0))
    return 0.0 if disc is None else share_in_disc(px, disc[0], disc[1], pad)


def find_fruits(
    world, views, files, cloud, cfg: VideoConfig, metric: bool, progress=None, colors=None
):
    """Associate the views' instances, size the tracks, and (for a segmenter's masks, with
    ``cfg.resplit``) cut each sized fruit's instances to its projected outline and do both
    again; a fruit found twice counted once, and last a track of a counted fruit's pieces not
    at all (:func:`drop_pieces`). With ``colors`` (:func:`keyframe_colors`) the
    fruits so found are sized once more on the outlines snapped to the colour edges
    (:func:`snapped_sizes`; the cuts and the count are made on the masks' own outlines, whose
    sizes ``cfg.resplit`` and ``cfg.duplicate_frac`` were chosen on).
    The dense ``cloud`` (or None) joins only that last sizing (or, without ``colors``, one of
    its own: :func:`dense_sizes`): which tracks are fruits is the outlines' decision alone, so
    the points refine the fruits counted without them and never remove one. With a
    segmenter's masks the sizes far out in the run's own then have their stds widened
    (:func:`size_outlier_doubt`, ``cfg.outlier_spreads``).
    Returns the views (as cut), all tracks, the records, their tracks and how many tracks were
    not sized."""
    cutting = cfg.resplit is not None and cfg.masks_dir is None
    rounds = cfg.resplit.rounds if cutting else 0
    if cfg.circle_split is not None and cfg.masks_dir is None:
        views, n_split = split_by_circles(views, cfg.circle_split, cfg.seed)
        log.info("%d instance(s) cut into one per fruit rim", n_split)
    fits: dict = {}
    for k in range(rounds + 1):
        obs = point_observations(world, files, views)
        tracks = associate(views, associate_config(cfg), world.points, obs)
        records, kept, n_out = measure_tracks(views, tracks, None, cfg, metric, progress, fits)
        sized = {id(t) for t in kept}
        records, kept, n_dup = drop_duplicates(records, kept, cfg.duplicate_frac)
        if k == rounds or not records:
            break
        spheres = [(r.center, 0.5 * r.diameter) for r in records]
        cut, n_cut = split_by_spheres(views, kept, spheres, cfg.resplit)
        if not n_cut:
            break
        log.info("%d instance(s) held a second fruit; associating again", n_cut)
        views = cut
    if cfg.pairs is not None and cutting and records:
        views, tracks, records, kept, n_out = pair_fruits(
            views, tracks, records, kept, sized, n_out, cfg, metric, progress
        )
    if colors is not None and records:
        records, n_kept = snapped_sizes(
            records, kept, views, tracks, cloud, cfg, metric, colors, progress
        )
        log.info("%d fruit(s) sized on the masks' own outlines (the snapped fit failed)", n_kept)
    elif cloud is not None and records:
        records = dense_sizes(records, kept, views, tracks, cloud, cfg, metric, progress)
    if unsized_views(cfg):
        records, kept, n_far = far_unsized(records, kept, views, tracks, cfg, metric, progress)
        n_out -= n_far
        log.info("%d fruit(s) counted that their outlines did not size", n_far)
    records, kept, n_in = drop_pieces(records, kept, views, cfg)
    log.info("%d track(s) of pieces of a counted fruit not counted", n_in)
    if cfg.masks_dir is None:
        records = size_outlier_doubt(records, cfg)
    if n_dup:
        log.info("%d fruit(s) found twice (two tracks of one fruit) counted once", n_dup)
    return views, tracks, records, kept, n_out


def pair_fruits(views, tracks, records, kept, sized, n_out, cfg: VideoConfig, metric, progress):
    """The tracks not sized (``sized``: the ids of those that were) that two touching fruits
    explain (:func:`pomona.video.pairs.split_pairs`) cut into one track per fruit, each sized
    from its own outlines (the normal sizing) and counted unless it is a counted fruit's
    duplicate. Returns the views (as cut), all tracks (each split one replaced by its two),
    the records, their tracks and how many tracks are not sized."""
    cands = pair_candidates(tracks, sized, views, cfg)
    typical = float(np.median([r.diameter for r in records]))
    views, splits = split_pairs(views, tracks, cands, outline_config(cfg), cfg.pairs, typical)
    if not splits:
        return views, tracks, records, kept, n_out
    gone = {id(s.track) for s in splits}
    tracks = tuple(t for t in tracks if id(t) not in gone) + tuple(
        f for s in splits for f in s.fruits if f.multi_view
    )
    new = [f for s in splits for f in s.fruits if f.multi_view]
    n_new = len(new)
    sep = np.radians(cfg.min_view_separation_deg)
    new = [f for f in new if distinct_views(f, views, sep) >= cfg.min_views]
    sized_new = _fit_tracks(new, views, tracks, None, cfg, _size_range(cfg, metric), None, progress)
    n0 = len(records)
    records, kept = list(records), list(kept)
    for t, found in zip(new, sized_new, strict=True):
        if found is not None:
            records.append(_track_record(found, t, views, len(records) + 1))
            kept.append(t)
    n_sized = len(records) - n0
    records, kept, n_twice = drop_duplicates(records, kept, cfg.duplicate_frac)
    log.info(
        "%d track(s) held two touching fruits: %d of their fruits sized, %d more counted (%d "
        "found twice)",
        len(splits),
        n_sized,
        len(records) - n0,
        n_twice,
    )
    return views, tracks, records, kept, n_out - len(splits) + n_new - n_sized


def pair_candidates(
    tracks: tuple[FruitTrack, ...], sized: set, views: list[View], cfg: VideoConfig
) -> list[FruitTrack]:
    """The tracks seen in ``cfg.min_views`` distinct keyframes or more whose ids are not in
    ``sized`` (the tracks the outline fit sized): those :func:`split_pairs` may find two fruits
    in."""
    sep = np.radians(cfg.min_view_separation_deg)
    return [
        t
        for t in tracks
        if t.multi_view and id(t) not in sized and distinct_views(t, views, sep) >= cfg.min_views
    ]


def unsized_views(cfg: VideoConfig) -> int:
    """The keyframes a track the ``max_relative_std`` cut left unsized needs to be counted
    (:attr:`VideoConfig.unsized_views`; 0: never)."""
    if cfg.unsized_views is not None:
        return cfg.unsized_views
    return SEGMENTER_UNSIZED_VIEWS if cfg.masks_dir is None else 0


def far_unsized(
    records: list[FruitRecord],
    kept: list[FruitTrack],
    views: list[View],
    tracks: tuple[FruitTrack, ...],
    cfg: VideoConfig,
    metric: bool,
    progress: Progress | None = None,
) -> tuple[list[FruitRecord], list[FruitTrack], int]:
    """The counted fruits (``records`` of ``kept``) and the tracks seen in
    :func:`unsized_views` distinct keyframes or more that were not counted only for their
    stated uncertainty (over ``cfg.max_relative_std``), each whose fit's centre lies at least
    ``cfg.unsized_sep`` times the sum of the radii from every fruit counted (those given and
    those added before it, most-seen first), with its fit's stated stds. Returns the records
    (the added numbered on), their tracks and how many were added."""
    least = unsized_views(cfg)
    if not least:
        return list(records), list(kept), 0
    sep = np.radians(cfg.min_view_separation_deg)
    counted = {id(t) for t in kept}
    cands = [
        (n, t)
        for t in tracks
        if t.multi_view and id(t) not in counted and (n := distinct_views(t, views, sep)) >= least
    ]
    cands.sort(key=lambda c: -c[0])
    loose = replace(cfg, max_relative_std=math.inf)
    cand_tracks = [t for _, t in cands]
    sized = _fit_tracks(
        cand_tracks, views, tracks, None, loose, _size_range(cfg, metric), None, progress
    )
    records, kept, n0 = list(records), list(kept), len(records)
    for t, found in zip(cand_tracks, sized, strict=True):
        if found is None:
            continue
        fit = found[0]
        if view_span(fit.center, t, views) < np.radians(cfg.unsized_span_deg):
            continue
        if all(
            np.linalg.norm(fit.center - r.center)
            >= cfg.unsized_sep * 0.5 * (fit.diameter + r.diameter)
            for r in records
        ):
            records.append(_track_record(found, t, views, len(records) + 1))
            kept.append(t)
    return records, kept, len(records) - n0


def _full_size(views: list[View], full: CameraIntrinsics, size) -> dict:
    """The views' instances by name, brought back to the full frames' size from the working
    resolution (``size``; None: they are at full size)."""
    if size is None:
        return {v.name: v.instances for v in views}
    shape = (full.height, full.width)
    return {v.name: full_size_instances(v.instances, shape) for v in views}


def without_sizes(cfg: VideoConfig) -> VideoConfig:
    """``cfg`` for a model without a metric scale: the fruit stages' size ranges (metres)
    opened, since a model unit is no known length."""
    free = (1e-12, 1e12)
    return replace(
        cfg,
        associate=replace(cfg.associate, diameter_range_m=free),
        outline=replace(cfg.outline, diameter_range_m=free),
    )


# --- the road --------------------------------------------------------------------------------
def run_video(
    path: str | Path,
    out: str | Path,
    config: VideoConfig | None = None,
    intrinsics_path: str | Path | None = None,
    progress: Progress | None = None,
) -> VideoResult:
    """Run the video road on a video file or an image folder; its stage results go under
    ``out`` (keyframes, masks, the SfM model), reused by a rerun whose inputs are unchanged.
    The outputs a user reads are written by :func:`pomona.io.video_outputs.write_video_outputs`.
    ``config``: the road's settings (default :class:`VideoConfig`).

    Raises:
        InputError: a video that does not open, too few keyframes, no fruit found.
        FitError: a failed reconstruction (how many images registered and why).
    """
    config = config or VideoConfig()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    times: dict[str, float] = {}
    reused: list[str] = []
    t0 = time.perf_counter()
    source = open_frames(path)
    guess = camera_guess(source, intrinsics_path)
    kf, again = choose_keyframes(source, config, out, progress)
    times["keyframes"] = time.perf_counter() - t0
    reused += ["keyframes"] if again else []
    t0 = time.perf_counter()
    instances, again = segment_keyframes(kf, config, out, progress)
    times["masks"] = time.perf_counter() - t0
    reused += ["masks"] if again else []
    t0 = time.perf_counter()
    guess, sfm, markers = camera_from_markers(
        kf, guess, config.scale, config.calibration, config.sfm
    )
    config = replace(config, sfm=sfm)
    rec, again = orient(kf, guess.intrinsics, config, out, progress)
    times["sfm"] = time.perf_counter() - t0
    reused += ["sfm"] if again else []
    t0 = time.perf_counter()
    scale, _det = find_scale(rec, kf, config.scale, config.ball, markers)
    scale = replace(
        scale, intrinsics_source=_INTRINSICS_SOURCE[guess.source], intrinsics_note=guess.note
    )
    size = working_size(rec.intrinsics.width, rec.intrinsics.height, _working_short_px(config))
    rec_w = working_reconstruction(rec, size)
    world, world_w = apply_scale(rec, scale), apply_scale(rec_w, scale)
    instances = instances_without_ball(instances, rec_w, kf, scale)
    times["scale"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    metric = scale.world_from_model is not None
    if not metric:
        config = without_sizes(config)
    und = undistorter(world_w)
    views, files = keyframe_views(world_w, kf, instances, und)
    cloud, dviews = None, []
    if config.dense is not None:
        cloud, dviews = dense_cloud(world_w, views, files, kf, und, config.dense)
    colors = None
    if snapping(config):
        # the dense views hold the undistorted keyframes already
        images = [d.image for d in dviews] or (und.image(read_rgb(kf.image_dir / f)) for f in files)
        colors = keyframe_colors(views, images, config.outline.edges.reach_px)
        del images
    del dviews
    views, tracks, records, kept, n_out = find_fruits(
        world_w, views, files, cloud, config, metric, progress, colors
    )
    times["fruits"] = time.perf_counter() - t0
    single = sum(not t.multi_view for t in tracks)
    return VideoResult(
        records=tuple(records),
        single_view=single,
        unsized=n_out,
        keyframes=kf,
        reconstruction=world,
        scale=scale,
        instances=_full_size(views, world.intrinsics, size),
        tracks=tuple(kept),
        times=times,
        reused=tuple(reused),
        camera_note=guess.note,
    )
