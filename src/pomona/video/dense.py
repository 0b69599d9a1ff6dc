"""Masked dense points of the fruit surfaces from keyframe pairs.

On a CPU the fruit surfaces come from OpenCV's semi-global matching (StereoSGBM) on rectified
keyframe pairs, under the fruit masks:

1. :func:`select_pairs`: each keyframe with its ``pairs_per_view`` best partners, those whose
   triangulation angle at the scene's middle depth lies in ``pair_angle_deg`` (closest to
   ``target_angle_deg`` first) and whose optical axes are within ``max_axis_angle_deg``.
2. :func:`masked_pair_points`: the rectifying rotation from ``cv2.stereoRectify`` on the relative
   pose; both images resampled into one window around view A's (eroded) fruit mask, flipped or
   transposed so that the disparity ``x_a - x_b`` is positive along rows; SGBM with the search
   range of the scene's depth range (its internal left-right check, optionally a full one on the
   mirrored pair and a second pass half a pixel over); the partner's fruit mask at the match;
   the disparity sampled at every mask pixel of view A, points on surfaces turned far from the
   line of sight dropped, and triangulated into world metres with
   ``sigma_z = z^2 / (f B) * sigma_d``.

   Measured on rendered trees with true poses and masks (7-8 keyframes on a 35-40 deg arc at
   1.2 m): 42 % of the mask pixels get a point at 1280x720 (median depth error 0.9 mm, 90th
   percentile 3.1 mm), 34-40 % at 640x360 (1.2-1.7 mm, 5.4-6.6 mm). The points towards a
   fruit's outline lie up to a few millimetres inside it, so spheres fitted to them come out
   too small.
3. :func:`fuse_points`: each pair's point is projected into the views of the pairs around it and
   compared with their depth at that pixel (forward-backward reprojection error and relative
   depth); points seen consistently by at least ``min_views`` images survive and are merged on a
   voxel grid (inverse-variance means).

The paper's own sphere measurement on that cloud is :mod:`pomona.video.paper_spheres`. Where
pycolmap was built with CUDA (:func:`patchmatch_available`) its
PatchMatch stereo could replace step 2; that path is not written here (nothing to test it on).

Frames and units: world points in metres; ``cam_from_world`` maps world to OpenCV camera
coordinates (x right, y down, z forward); pixel centres at integer coordinates.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import cv2
import numpy as np

from pomona.camera import CameraIntrinsics
from pomona.errors import InputError

log = logging.getLogger(__name__)

__all__ = [
    "DenseConfig",
    "DenseView",
    "FruitCloud",
    "PairPoints",
    "agreeing_points",
    "dense_fruit_cloud",
    "depth_range_from_points",
    "fuse_points",
    "masked_pair_points",
    "patchmatch_available",
    "select_pairs",
]

_SGBM_MODES = {
    "sgbm": cv2.STEREO_SGBM_MODE_SGBM,
    "hh": cv2.STEREO_SGBM_MODE_HH,
    "sgbm_3way": cv2.STEREO_SGBM_MODE_SGBM_3WAY,
    "hh4": cv2.STEREO_SGBM_MODE_HH4,
}


# --- inputs and settings ----------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class DenseView:
    """One keyframe with its pose and fruit mask (metric, already scaled).

    Attributes:
        name: unique name of the keyframe.
        image: (H, W, 3) uint8 RGB, undistorted.
        cam_from_world: (3, 4) float64, ``x_cam = R @ x_world + t`` in metres.
        intrinsics: pinhole camera of ``image``.
        mask: (H, W) bool, the union of the fruit instance masks.
        instance_ids: optional (H, W) int32 instance id per pixel (0: none; ids >= 1).
    """

    name: str
    image: np.ndarray
    cam_from_world: np.ndarray
    intrinsics: CameraIntrinsics
    mask: np.ndarray
    instance_ids: np.ndarray | None = None

    def __post_init__(self) -> None:
        what = f"keyframe '{self.name}'"
        img = np.asarray(self.image)
        if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
            raise InputError(
                f"{what}: image must be (H, W, 3) uint8 RGB, got {img.shape} {img.dtype}"
            )
        self.intrinsics.check_image(img.shape, f"{what}: image")
        pose = np.asarray(self.cam_from_world, dtype=np.float64)
        if pose.shape != (3, 4) or not np.isfinite(pose).all():
            raise InputError(
                f"{what}: cam_from_world must be a finite (3, 4) matrix, got {pose.shape}"
            )
        r = pose[:, :3]
        if not np.allclose(r.T @ r, np.eye(3), atol=1e-6) or np.linalg.det(r) < 0:
            raise InputError(f"{what}: cam_from_world's rotation is not a proper rotation")
        mask = np.asarray(self.mask)
        if mask.shape != img.shape[:2]:
            raise InputError(f"{what}: mask is {mask.shape} but the image is {img.shape[:2]}")
        object.__setattr__(self, "image", img)
        object.__setattr__(self, "cam_from_world", pose)
        object.__setattr__(self, "mask", mask.astype(bool, copy=False))
        if self.instance_ids is not None:
            ids = np.asarray(self.instance_ids)
            if ids.shape != img.shape[:2] or not np.issubdtype(ids.dtype, np.integer):
                raise InputError(
                    f"{what}: instance_ids must be an (H, W) integer map like the image "
                    f"{img.shape[:2]}, got {ids.shape} {ids.dtype}"
                )
            object.__setattr__(self, "instance_ids", ids.astype(np.int32, copy=False))

    @property
    def rotation(self) -> np.ndarray:
        """(3, 3) ``R`` of ``cam_from_world``."""
        return self.cam_from_world[:, :3]

    @property
    def translation(self) -> np.ndarray:
        """(3,) ``t`` of ``cam_from_world``, metres."""
        return self.cam_from_world[:, 3]

    @property
    def center(self) -> np.ndarray:
        """(3,) camera centre in the world frame, metres."""
        return -self.rotation.T @ self.translation

    def to_cam(self, points: np.ndarray) -> np.ndarray:
        """(N, 3) world points -> (N, 3) camera-frame points, metres."""
        return points @ self.rotation.T + self.translation


@dataclass(frozen=True)
class DenseConfig:
    """Settings of the masked dense matching and its fusion.

    Attributes:
        depth_range_m: (near, far) depth of the fruits from the cameras, metres; sets the
            disparity search range of every pair (see :func:`depth_range_from_points`). Required.
        pairs_per_view: partners matched with each keyframe (k best by triangulation angle).
        pair_angle_deg: (min, max) triangulation angle, degrees, at the point on a view's axis
            at the middle depth; partners outside are never chosen.
        target_angle_deg: the preferred triangulation angle; partners are ranked by the distance
            of their angle to it.
        max_axis_angle_deg: largest angle between the two optical axes of a pair, degrees.
        block_size: SGBM matching block (odd, pixels). Fruit domes come out flatter (points too
            far) the larger the block and the penalties: 3 and 1/4 halve the bias of OpenCV's
            usual 5 and 8/32 (0.3 -> 0.1 pixel on rendered fruit).
        p1_factor, p2_factor: SGBM smoothness penalties ``P1 = p1_factor * 3 * block_size^2``
            and ``P2 = p2_factor * 3 * block_size^2`` (disparity change of 1 and of more).
        uniqueness_ratio: SGBM's margin (per cent) by which the best cost must win.
        speckle_window_px: largest blob of disparities (pixels) removed as a speckle (0: off).
        speckle_range_px: largest disparity step within one blob, pixels.
        disp12_max_diff_px: SGBM's internal left-right check (pixels; negative: off).
        lr_max_diff_px: a full left-right check against SGBM on the mirrored pair: largest
            disagreement of the two disparities, pixels; None (default) leaves the check to
            SGBM's internal one (``disp12_max_diff_px``), which removes as much on fruit at half
            the time.
        sgbm_mode: "sgbm_3way" (fast), "sgbm" (5 paths), "hh" (8 paths) or "hh4".
        half_pixel_pass: SGBM's sub-pixel disparities lock towards whole pixels (errors up to a
            quarter pixel that follow the fractional part); a second pass against view B
            resampled half a pixel along the rows has the opposite error, and the mean of the
            two (where they agree within a pixel) cancels most of it (on fruit: median depth
            error -12 %). Off by default: it takes 2.8 times as long.
        max_slant_deg: points where the surface turns further than this from view A's line of
            sight (estimated from a plane fitted to the disparities around each pixel) are
            dropped: towards a fruit's outline SGBM's fronto-parallel windows and smoothness
            give disparities too small by up to a pixel (points inside the fruit); None keeps
            all.
        slant_radius_px: half-size of the window of that plane fit, pixels.
        mask_erode_px: view A's mask is eroded by this many pixels before sampling: SGBM's
            paths carry the background's smaller disparities some 3 pixels into the fruit.
        mask_margin_px: background kept around the masks in the matched images (pixels); the
            rest is blacked out so that nothing outside the fruit is matched (None: the whole
            images are matched).
        require_partner_mask: keep a disparity only where its match lies in the partner's mask.
        sigma_disparity_px: standard error of one disparity (matching and 1/16-pixel
            quantisation), pixels: ``sigma_z = z^2 / (f B) * sigma_disparity_px``; 0.2 makes
            the robust spread of error / sigma 0.9-1.0 on rendered fruit.
        max_disparities: largest disparity search range of one pair (the near depth is raised
            to fit).
        max_reprojection_px: fusion: largest forward-backward reprojection error of a point
            through another pair's depth, pixels.
        max_depth_rel: fusion: largest relative depth difference to another pair's depth.
        min_views: fusion: least number of distinct images whose matching agrees on a point
            (the pair's own two count).
        voxel_size_m: fused points within one voxel of this edge are merged (None: no merging).
        fruit_min_points: fewest fused points of a fruit for them to join its fit.
        gate_sigmas: a fruit's points join its fit only within this many of their measured
            sigmas of the surface its outlines give (:func:`agreeing_points`).
        refine_sigmas: the fit with the points replaces the outlines' only where its diameter
            moves by at most this many standard deviations of the difference of the two
            nested estimates (the square root of the difference of their variances); 2, by
            reasoning, not swept.
    """

    depth_range_m: tuple[float, float] | None = None
    pairs_per_view: int = 2
    pair_angle_deg: tuple[float, float] = (5.0, 25.0)
    target_angle_deg: float = 10.0
    max_axis_angle_deg: float = 40.0
    block_size: int = 3
    p1_factor: float = 1.0
    p2_factor: float = 4.0
    uniqueness_ratio: int = 10
    speckle_window_px: int = 100
    speckle_range_px: int = 2
    disp12_max_diff_px: int = 1
    lr_max_diff_px: float | None = None
    sgbm_mode: str = "sgbm_3way"
    half_pixel_pass: bool = False
    max_slant_deg: float | None = 55.0
    slant_radius_px: int = 2
    mask_erode_px: int = 2
    mask_margin_px: int | None = 4
    require_partner_mask: bool = True
    sigma_disparity_px: float = 0.2
    max_disparities: int = 512
    max_reprojection_px: float = 2.0
    max_depth_rel: float = 0.005
    min_views: int = 3
    voxel_size_m: float | None = 0.0015
    fruit_min_points: int = 20
    gate_sigmas: float = 3.0
    refine_sigmas: float = 2.0

    def __post_init__(self) -> None:
        if self.depth_range_m is not None:
            near, far = self.depth_range_m
            if not (math.isfinite(near) and math.isfinite(far) and 0 < near < far):
                raise InputError(
                    f"DenseConfig: depth_range_m must be (near, far) metres with 0 < near < far, "
                    f"got {self.depth_range_m}"
                )
        lo, hi = self.pair_angle_deg
        if not 0 < lo < hi < 90:
            raise InputError(
                f"DenseConfig: pair_angle_deg must be (min, max) with 0 < min < max < 90, "
                f"got {self.pair_angle_deg}"
            )
        if self.pairs_per_view < 1:
            raise InputError(f"DenseConfig: pairs_per_view must be >= 1, got {self.pairs_per_view}")
        if self.block_size < 1 or self.block_size % 2 == 0:
            raise InputError(f"DenseConfig: block_size must be odd and >= 1, got {self.block_size}")
        if self.sgbm_mode not in _SGBM_MODES:
            raise InputError(
                f"DenseConfig: sgbm_mode must be one of {sorted(_SGBM_MODES)}, got {self.sgbm_mode!r}"
            )
        if self.sigma_disparity_px <= 0 or self.max_reprojection_px <= 0 or self.max_depth_rel <= 0:
            raise InputError(
                "DenseConfig: sigma_disparity_px, max_reprojection_px and max_depth_rel must be > 0"
            )
        if self.min_views < 2:
            raise InputError(f"DenseConfig: min_views must be >= 2, got {self.min_views}")
        if self.max_disparities < 16:
            raise InputError(
                f"DenseConfig: max_disparities must be >= 16, got {self.max_disparities}"
            )
        if self.voxel_size_m is not None and not self.voxel_size_m > 0:
            raise InputError(
                f"DenseConfig: voxel_size_m must be > 0 or None, got {self.voxel_size_m}"
            )
        if self.max_slant_deg is not None and not 0 < self.max_slant_deg <= 90:
            raise InputError(
                f"DenseConfig: max_slant_deg must lie in (0, 90] or be None, got {self.max_slant_deg}"
            )
        if self.slant_radius_px < 1:
            raise InputError(
                f"DenseConfig: slant_radius_px must be >= 1, got {self.slant_radius_px}"
            )
        if self.mask_erode_px < 0 or (self.mask_margin_px or 0) < 0:
            raise InputError("DenseConfig: mask_erode_px and mask_margin_px must be >= 0")
        if self.fruit_min_points < 1 or not self.gate_sigmas > 0 or not self.refine_sigmas > 0:
            raise InputError(
                "DenseConfig: fruit_min_points must be >= 1, gate_sigmas and refine_sigmas > 0"
            )

    def depth_range(self) -> tuple[float, float]:
        """``depth_range_m``, or :class:`InputError` when it was not set."""
        if self.depth_range_m is None:
            raise InputError(
                "DenseConfig.depth_range_m is not set: give the fruits' (near, far) depth in "
                "metres, e.g. depth_range_from_points(sparse_points, views)"
            )
        return self.depth_range_m


# --- outputs ----------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class PairPoints:
    """Dense points of view A's fruit pixels from one rectified pair (A, B).

    Attributes:
        name_a, name_b: the two keyframes' names.
        points: (N, 3) float64 world points, metres.
        sigma: (N,) float64 standard uncertainty of each point along view A's ray, metres.
        pixels: (N, 2) int64 pixel (u, v) of view A each point was measured at.
        depth: (N,) float64 depth of each point along view A's z axis, metres.
        instance: (N,) int32 view A's instance id at the pixel; -1 without an instance map.
        baseline_m: distance between the two camera centres, metres.
        n_mask: number of pixels in view A's fruit mask (before erosion).
    """

    name_a: str
    name_b: str
    points: np.ndarray
    sigma: np.ndarray
    pixels: np.ndarray
    depth: np.ndarray
    instance: np.ndarray
    baseline_m: float
    n_mask: int

    @property
    def coverage(self) -> float:
        """Share of view A's mask pixels with a point."""
        return len(self.points) / self.n_mask if self.n_mask else 0.0


@dataclass(frozen=True, eq=False)
class FruitCloud:
    """The fused masked cloud of the fruit surfaces.

    Attributes:
        points: (N, 3) float64 world points, metres.
        sigma: (N,) float64 standard uncertainty of each point along its viewing ray, metres.
        labels: (N, 2) int32 ``(view index, instance id)`` the point was measured in (the
            member with the smallest sigma after merging); the instance id is -1 where the
            view had no instance map.
        n_views: (N,) int32 distinct images whose matching agrees on the point.
        view_names: names of the views ``labels[:, 0]`` indexes.
    """

    points: np.ndarray
    sigma: np.ndarray
    labels: np.ndarray
    n_views: np.ndarray
    view_names: tuple[str, ...] = field(default=())

    def __len__(self) -> int:
        return len(self.points)


# --- pair selection ---------------------------------------------------------------------------
def _angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    c = float(a @ b / (np.linalg.norm(a) * np.linalg.norm(b)))
    return math.degrees(math.acos(min(1.0, max(-1.0, c))))


def select_pairs(views: Sequence[DenseView], config: DenseConfig) -> list[tuple[int, int]]:
    """Ordered pairs ``(a, b)`` of view indices: each view ``a`` with its best partners.

    A partner's triangulation angle is measured at the point on view ``a``'s optical axis at the
    middle (geometric mean) of ``config.depth_range_m``; it must lie in ``pair_angle_deg``, the
    axes within ``max_axis_angle_deg`` and that point in front of and inside the partner's image.

    Raises:
        InputError: fewer than 2 views, duplicate names, no depth range.
    """
    _check_views(views)
    near, far = config.depth_range()
    mid = math.sqrt(near * far)
    lo, hi = config.pair_angle_deg
    out: list[tuple[int, int]] = []
    for a, va in enumerate(views):
        axis_a = va.rotation[2]
        x = va.center + mid * axis_a
        ranked = []
        for b, vb in enumerate(views):
            if b == a or _angle_deg(axis_a, vb.rotation[2]) > config.max_axis_angle_deg:
                continue
            ang = _angle_deg(x - va.center, x - vb.center)
            xb = vb.to_cam(x[None])[0]
            if not lo <= ang <= hi or xb[2] <= 0:
                continue
            u, v = vb.intrinsics.project(xb[None])[0]
            if 0 <= u < vb.intrinsics.width and 0 <= v < vb.intrinsics.height:
                ranked.append((abs(ang - config.target_angle_deg), b))
        ranked.sort()
        out.extend((a, b) for _, b in ranked[: config.pairs_per_view])
    return out


def _check_views(views: Sequence[DenseView]) -> None:
    if len(views) < 2:
        raise InputError(f"dense matching needs at least 2 keyframes, got {len(views)}")
    names = [v.name for v in views]
    if len(set(names)) != len(names):
        dup = sorted({n for n in names if names.count(n) > 1})
        raise InputError(f"keyframe names must be unique; repeated: {dup[:5]}")


# --- rectification ----------------------------------------------------------------------------
@dataclass(frozen=True)
class _Rectified:
    """A pair in canonical rectified coordinates: disparity ``x_a - x_b > 0`` along rows."""

    r_rect_a: np.ndarray  # (3, 3) rect-from-camA
    r_rect_b: np.ndarray  # (3, 3) rect-from-camB
    f: float  # rectified focal length, pixels (principal point at 0)
    flip: np.ndarray  # (2, 2) signed permutation: rect (u, v) = flip @ canonical (x, y)
    baseline: float  # metres


def _rectify(va: DenseView, vb: DenseView) -> _Rectified:
    """The rectifying rotations of ``cv2.stereoRectify`` for the relative pose B-from-A."""
    r_ba = vb.rotation @ va.rotation.T
    t_ba = vb.translation - r_ba @ va.translation
    baseline = float(np.linalg.norm(t_ba))
    size = (va.intrinsics.width, va.intrinsics.height)
    r1, _r2, p1, _p2, _q, _roi1, _roi2 = cv2.stereoRectify(
        va.intrinsics.K,
        np.zeros(5),
        vb.intrinsics.K,
        np.zeros(5),
        size,
        r_ba,
        t_ba.reshape(3, 1),
        alpha=-1,
    )
    r_rect_a = np.asarray(r1, dtype=np.float64)
    r_rect_b = r_rect_a @ r_ba.T  # both rectified cameras share one orientation
    t_rect = r_rect_a @ (va.rotation @ (vb.center - va.center))  # B's centre in rect-A frame
    axis = 0 if abs(t_rect[0]) >= abs(t_rect[1]) else 1
    sign = 1.0 if t_rect[axis] > 0 else -1.0
    flip = np.zeros((2, 2))
    flip[axis, 0] = sign  # canonical x runs along the baseline
    flip[1 - axis, 1] = 1.0
    return _Rectified(r_rect_a, r_rect_b, float(p1[0, 0]), flip, baseline)


def _to_canonical(rect: _Rectified, r_rect: np.ndarray, intr: CameraIntrinsics, uv: np.ndarray):
    """(N, 2) original pixels of one view -> (N, 2) canonical rectified coordinates."""
    rays = np.column_stack([(uv[:, 0] - intr.cx) / intr.fx, (uv[:, 1] - intr.cy) / intr.fy])
    rays = np.column_stack([rays, np.ones(len(uv))]) @ r_rect.T
    rect_uv = rect.f * rays[:, :2] / rays[:, 2:3]
    return rect_uv @ rect.flip  # flip is orthogonal: canonical = flip.T @ rect


def _remap_maps(rect: _Rectified, r_rect, intr: CameraIntrinsics, x0: float, y0: float, w, h):
    """Maps (h, w) float32 from a canonical window at (x0, y0) to one view's original pixels."""
    xs, ys = np.meshgrid(np.arange(w, dtype=np.float64) + x0, np.arange(h, dtype=np.float64) + y0)
    can = np.stack([xs.ravel(), ys.ravel()], axis=1)
    rect_uv = can @ rect.flip.T
    rays = np.column_stack([rect_uv / rect.f, np.ones(len(can))]) @ r_rect  # rect -> camera
    z = rays[:, 2]
    ok = z > 1e-9
    u = np.where(ok, intr.fx * rays[:, 0] / np.where(ok, z, 1) + intr.cx, -1e6)
    v = np.where(ok, intr.fy * rays[:, 1] / np.where(ok, z, 1) + intr.cy, -1e6)
    return u.reshape(h, w).astype(np.float32), v.reshape(h, w).astype(np.float32)


def _disparity_range(rect: _Rectified, va: DenseView, uv: np.ndarray, depth_range) -> np.ndarray:
    """(2,) least and largest canonical disparity of view A's pixels ``uv`` over the depths."""
    intr = va.intrinsics
    rays = np.column_stack(
        [(uv[:, 0] - intr.cx) / intr.fx, (uv[:, 1] - intr.cy) / intr.fy, np.ones(len(uv))]
    )
    z_rect = np.concatenate([(d * rays @ rect.r_rect_a.T)[:, 2] for d in depth_range])
    z_rect = z_rect[z_rect > 1e-6]
    if not len(z_rect):
        raise InputError(f"keyframe '{va.name}': its fruit lies behind the rectified camera")
    d = rect.f * rect.baseline / z_rect
    return np.array([d.min(), d.max()])


# --- matching ---------------------------------------------------------------------------------
def _sgbm(config: DenseConfig, n_disp: int):
    bs = config.block_size
    return cv2.StereoSGBM_create(
        minDisparity=0,
        numDisparities=n_disp,
        blockSize=bs,
        P1=int(config.p1_factor * 3 * bs * bs),
        P2=int(config.p2_factor * 3 * bs * bs),
        disp12MaxDiff=int(config.disp12_max_diff_px),
        uniquenessRatio=int(config.uniqueness_ratio),
        speckleWindowSize=int(config.speckle_window_px),
        speckleRange=int(config.speckle_range_px),
        preFilterCap=63,
        mode=_SGBM_MODES[config.sgbm_mode],
    )


def _disparities(img_a, img_b, n_disp: int, config: DenseConfig) -> np.ndarray:
    """(h, w) float32 disparity of the left window (NaN where invalid), left-right checked."""
    matcher = _sgbm(config, n_disp)
    raw = matcher.compute(img_a, img_b)
    disp = raw.astype(np.float32) / 16.0
    disp[raw < 0] = np.nan
    if config.lr_max_diff_px is not None:
        raw_b = matcher.compute(img_b[:, ::-1].copy(), img_a[:, ::-1].copy())[:, ::-1]
        disp_b = raw_b.astype(np.float32) / 16.0
        disp_b[raw_b < 0] = np.nan
        w = disp.shape[1]
        ys, xs = np.nonzero(np.isfinite(disp))
        xb = np.rint(xs - disp[ys, xs]).astype(np.int64)
        inside = (xb >= 0) & (xb < w)
        agree = np.zeros(len(xs), bool)
        agree[inside] = np.abs(disp_b[ys[inside], xb[inside]] - disp[ys[inside], xs[inside]]) <= (
            config.lr_max_diff_px
        )
        disp[ys[~agree], xs[~agree]] = np.nan
    return disp


def _slant_tan(disp: np.ndarray, offset: float, f: float, radius: int) -> np.ndarray:
    """(h, w) tangent of the surface's slant from the line of sight, from a least-squares plane
    fitted to the valid disparities ``disp + offset`` in a (2 r + 1)^2 window:
    ``tan = f |grad d| / d`` (from ``z = f B / d``); NaN where fewer than 6 are valid."""
    valid = np.isfinite(disp)
    w = valid.astype(np.float64)
    dv = np.where(valid, disp, 0.0).astype(np.float64)
    oy, ox = np.mgrid[-radius : radius + 1, -radius : radius + 1].astype(np.float64)

    def conv(img, k):
        return cv2.filter2D(img, cv2.CV_64F, k[::-1, ::-1], borderType=cv2.BORDER_CONSTANT)

    one = np.ones_like(ox)
    s = {name: conv(w, k) for name, k in
         (("1", one), ("x", ox), ("y", oy), ("xx", ox * ox), ("yy", oy * oy), ("xy", ox * oy))}  # fmt: skip
    t = {name: conv(dv, k) for name, k in (("1", one), ("x", ox), ("y", oy))}
    # Centred normal equations of d = c + gx x + gy y.
    n = np.maximum(s["1"], 1e-9)
    mx, my, md = s["x"] / n, s["y"] / n, t["1"] / n
    sxx, syy, sxy = s["xx"] - n * mx * mx, s["yy"] - n * my * my, s["xy"] - n * mx * my
    sxd, syd = t["x"] - n * mx * md, t["y"] - n * my * md
    det = sxx * syy - sxy * sxy
    with np.errstate(invalid="ignore", divide="ignore"):
        gx = (syy * sxd - sxy * syd) / det
        gy = (sxx * syd - sxy * sxd) / det
        out = f * np.hypot(gx, gy) / np.where(valid, disp + offset, np.nan)
    out[(s["1"] < 6) | ~valid | ~(np.abs(det) > 1e-9)] = np.nan
    return out


def _sample(disp: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Disparity at float positions ``xy`` (N, 2): bilinear where the four neighbours are valid
    and within one pixel of each other, else the nearest valid neighbour, else NaN."""
    h, w = disp.shape
    x0 = np.clip(np.floor(xy[:, 0]).astype(np.int64), 0, w - 2)
    y0 = np.clip(np.floor(xy[:, 1]).astype(np.int64), 0, h - 2)
    fx = np.clip(xy[:, 0] - x0, 0, 1)
    fy = np.clip(xy[:, 1] - y0, 0, 1)
    q = np.stack([disp[y0, x0], disp[y0, x0 + 1], disp[y0 + 1, x0], disp[y0 + 1, x0 + 1]], 1)
    wts = np.stack([(1 - fx) * (1 - fy), fx * (1 - fy), (1 - fx) * fy, fx * fy], 1)
    out = np.full(len(xy), np.nan, dtype=np.float64)
    with np.errstate(invalid="ignore"):
        smooth = q.max(1) - q.min(1) <= 1.0  # False where any neighbour is NaN
    out[smooth] = (q[smooth] * wts[smooth]).sum(1)
    near = np.argmax(np.where(np.isfinite(q), wts, -1.0), axis=1)
    val = q[np.arange(len(xy)), near]
    rest = ~smooth & np.isfinite(val)
    out[rest] = val[rest]
    return out


def _rectified_window(view: DenseView, r_rect, rect, x0: float, y0: float, w: int, h: int, config):
    """One view's canonical rectified window at (x0, y0) of (h, w): its image, blacked out off
    its mask (plus ``mask_margin_px``), and its fruit mask."""
    mx, my = _remap_maps(rect, r_rect, view.intrinsics, x0, y0, w, h)
    img = cv2.remap(view.image, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
    m8 = view.mask.astype(np.uint8)
    mask = cv2.remap(m8, mx, my, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT) > 0
    if config.mask_margin_px is not None:
        keep = mask
        if config.mask_margin_px:
            k = 2 * config.mask_margin_px + 1
            grown = cv2.dilate(m8, np.ones((k, k), np.uint8))
            keep = cv2.remap(grown, mx, my, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT) > 0
        img[~keep] = 0
    return img, mask


def _window_disparity(va, vb, rect, bbox, shift, n_disp, margin, config):
    """SGBM disparities of the canonical window around view A's mask, window origin, B's mask.

    The window reaches ``n_disp`` columns left of view A's mask (the search range) and, for
    the left-right check, as many right of it (B's own search range of its matches); B's window
    starts ``shift`` columns further left so that window disparities run from 0."""
    x0, y0, x1, y1 = bbox
    right = n_disp if config.lr_max_diff_px is not None else 0
    w, h = int(x1 - x0 + 1 + n_disp + right + 2 * margin), int(y1 - y0 + 1 + 2 * margin)
    ox, oy = x0 - margin - n_disp, y0 - margin
    img_a, _ = _rectified_window(va, rect.r_rect_a, rect, ox, oy, w, h, config)
    img_b, mask_b = _rectified_window(vb, rect.r_rect_b, rect, ox - shift, oy, w, h, config)
    disp = _disparities(img_a, img_b, n_disp, config)
    if config.half_pixel_pass:
        img_s, _ = _rectified_window(vb, rect.r_rect_b, rect, ox - shift + 0.5, oy, w, h, config)
        disp_s = _disparities(img_a, img_s, n_disp, config) - 0.5
        with np.errstate(invalid="ignore"):
            agree = np.abs(disp - disp_s) <= 1.0
        disp = np.where(agree, 0.5 * (disp + disp_s), np.nan).astype(np.float32)
    return disp, mask_b, (ox, oy)


def masked_pair_points(view_a: DenseView, view_b: DenseView, config: DenseConfig) -> PairPoints:
    """Dense points of view A's fruit pixels by SGBM on the rectified pair (A, B).

    Args:
        view_a: the reference keyframe (points at its mask pixels).
        view_b: the partner keyframe.
        config: settings; ``depth_range_m`` is required.

    Returns:
        :class:`PairPoints` (possibly empty when nothing matched).

    Raises:
        InputError: no depth range; the same camera centre (no baseline); a baseline along
            view A's viewing direction (nothing can be rectified); images of different sizes.
    """
    near, far = config.depth_range()
    if view_a.image.shape != view_b.image.shape:
        raise InputError(
            f"keyframes '{view_a.name}' and '{view_b.name}' differ in size "
            f"({view_a.image.shape[:2]} vs {view_b.image.shape[:2]}); give them at one resolution"
        )
    _check_baseline(view_a, view_b, near)
    empty = _empty_pair(view_a, view_b)
    n_mask = int(np.count_nonzero(view_a.mask))
    if n_mask == 0:
        log.debug("pair %s-%s: view A has an empty fruit mask", view_a.name, view_b.name)
        return empty
    rect = _rectify(view_a, view_b)
    m = view_a.mask
    if config.mask_erode_px:
        k = 2 * config.mask_erode_px + 1
        m = cv2.erode(m.astype(np.uint8), np.ones((k, k), np.uint8)) > 0
    vs, us = np.nonzero(m)
    if not len(us):
        return empty
    uv = np.column_stack([us, vs]).astype(np.float64)
    can = _to_canonical(rect, rect.r_rect_a, view_a.intrinsics, uv)
    d_lo, d_hi = _disparity_range(rect, view_a, uv, (near, far))
    d_lo = math.floor(d_lo) - 2
    n_disp = 16 * math.ceil((d_hi + 2 - d_lo) / 16)
    if n_disp > config.max_disparities:
        log.warning(
            "pair %s-%s: %d disparities needed, searching the farthest %d only (raise "
            "max_disparities or narrow depth_range_m)",
            view_a.name, view_b.name, n_disp, config.max_disparities,
        )  # fmt: skip
        n_disp = config.max_disparities
    margin = config.block_size // 2 + 2
    bbox = (*np.floor(can.min(0)), *np.ceil(can.max(0)))
    disp, mask_b, (ox, oy) = _window_disparity(
        view_a, view_b, rect, bbox, d_lo, n_disp, margin, config
    )
    d_win = _sample(disp, can - (ox, oy))
    ok = np.isfinite(d_win)
    if config.max_slant_deg is not None and config.max_slant_deg < 90:
        tan = _slant_tan(disp, d_lo, rect.f, config.slant_radius_px)
        xi = np.clip(np.rint(can[:, 0] - ox).astype(np.int64), 0, disp.shape[1] - 1)
        yi = np.clip(np.rint(can[:, 1] - oy).astype(np.int64), 0, disp.shape[0] - 1)
        with np.errstate(invalid="ignore"):
            ok &= tan[yi, xi] <= math.tan(math.radians(config.max_slant_deg))
    if config.require_partner_mask:
        xb = np.rint(can[:, 0] - ox - np.where(ok, d_win, 0.0)).astype(np.int64)
        yb = np.rint(can[:, 1] - oy).astype(np.int64)
        inside = ok & (xb >= 0) & (xb < mask_b.shape[1])
        ok &= inside
        ok[inside] &= mask_b[yb[inside], xb[inside]]
    d = d_win[ok] + d_lo
    ok_idx = np.nonzero(ok)[0]
    pos = d > 0.5
    d, ok_idx = d[pos], ok_idx[pos]
    return _triangulate(view_a, view_b, rect, can[ok_idx], d, uv[ok_idx], n_mask, config)


def _check_baseline(va: DenseView, vb: DenseView, near: float) -> None:
    base = vb.center - va.center
    b = float(np.linalg.norm(base))
    if b < 1e-3 * near:
        raise InputError(
            f"keyframes '{va.name}' and '{vb.name}' share one camera centre (baseline {b:.3g} m): "
            "no depth can be triangulated; pair views taken from different places"
        )
    along = abs(float(base @ va.rotation[2])) / b
    if along > math.cos(math.radians(15.0)):
        raise InputError(
            f"keyframes '{va.name}' and '{vb.name}': the baseline points along the viewing "
            "direction (the camera moved forward), so the pair cannot be rectified; "
            "pair views displaced sideways"
        )


def _empty_pair(va: DenseView, vb: DenseView) -> PairPoints:
    n = int(np.count_nonzero(va.mask))
    return PairPoints(
        va.name, vb.name, np.zeros((0, 3)), np.zeros(0), np.zeros((0, 2), np.int64),
        np.zeros(0), np.zeros(0, np.int32), float(np.linalg.norm(vb.center - va.center)), n,
    )  # fmt: skip


def _triangulate(va, vb, rect, can, d, uv, n_mask, config) -> PairPoints:
    """World points of canonical positions ``can`` (N, 2) at disparities ``d`` (N,)."""
    z = rect.f * rect.baseline / d
    rect_uv = can @ rect.flip.T
    x_rect = np.column_stack([rect_uv * (z / rect.f)[:, None], z])
    x_a = x_rect @ rect.r_rect_a  # rect -> camera A
    world = (x_a - va.translation) @ va.rotation
    sigma_z = z**2 / (rect.f * rect.baseline) * config.sigma_disparity_px
    sigma = sigma_z * np.linalg.norm(x_rect, axis=1) / z  # along the ray
    px = uv.astype(np.int64)
    if va.instance_ids is None:
        inst = np.full(len(px), -1, np.int32)
    else:
        inst = va.instance_ids[px[:, 1], px[:, 0]].astype(np.int32)
        inst[inst <= 0] = -1
    return PairPoints(
        va.name, vb.name, world, sigma, px, x_a[:, 2].copy(), inst, rect.baseline, n_mask
    )


# --- fusion -----------------------------------------------------------------------------------
class _DepthLookup:
    """One pair's depths by view-A pixel (sorted linear pixel indices, binary search)."""

    def __init__(self, pair: PairPoints, width: int) -> None:
        keys = pair.pixels[:, 1] * width + pair.pixels[:, 0]
        order = np.argsort(keys, kind="stable")
        self.keys = keys[order]
        self.depth = pair.depth[order]
        self.width = width

    def at(self, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        """(N,) depth at integer pixels (u, v), NaN where the pair has no point."""
        q = v * self.width + u
        idx = np.searchsorted(self.keys, q)
        out = np.full(len(q), np.nan)
        if len(self.keys):
            idx = np.minimum(idx, len(self.keys) - 1)
            hit = self.keys[idx] == q
            out[hit] = self.depth[idx[hit]]
        return out


def _consistent(p: PairPoints, va: DenseView, vq: DenseView, look: _DepthLookup, config):
    """(N,) bool: which of ``p``'s points another pair (reference ``vq``) confirms: the point
    projects onto one of its depths within ``max_depth_rel``, and that depth's 3D point projects
    back into view A within ``max_reprojection_px`` of the point's own pixel."""
    intr = vq.intrinsics
    xq = vq.to_cam(p.points)
    front = xq[:, 2] > 1e-6
    uv = intr.project(np.where(front[:, None], xq, 1.0))
    ui, vi = np.rint(uv[:, 0]).astype(np.int64), np.rint(uv[:, 1]).astype(np.int64)
    inside = front & (ui >= 0) & (ui < intr.width) & (vi >= 0) & (vi < intr.height)
    ok = np.zeros(len(p.points), bool)
    idx = np.nonzero(inside)[0]
    dq = look.at(ui[idx], vi[idx])
    with np.errstate(invalid="ignore"):
        good = np.abs(xq[idx, 2] - dq) <= config.max_depth_rel * dq
    idx, dq = idx[good], dq[good]
    back = intr.points_at(ui[idx].astype(float), vi[idx].astype(float), dq)
    world = (back - vq.translation) @ vq.rotation
    xa = va.to_cam(world)
    fine = xa[:, 2] > 1e-6
    uva = va.intrinsics.project(np.where(fine[:, None], xa, 1.0))
    err = np.linalg.norm(uva - p.pixels[idx], axis=1)
    ok[idx[fine & (err <= config.max_reprojection_px)]] = True
    return ok


def fuse_points(
    pairs: Sequence[PairPoints], views: Sequence[DenseView], config: DenseConfig
) -> FruitCloud:
    """Keep the pair points that other pairs confirm, and merge them on a voxel grid.

    A point of pair (A, B) is checked against every other pair whose reference view is A, B or
    one of their partners: the point must project onto one of that pair's depths within
    ``max_depth_rel``, and the 3D point of that depth back into view A within
    ``max_reprojection_px`` of its own pixel. ``n_views`` counts the distinct images of the
    pairs that agree (A and B included), and points under ``config.min_views`` are dropped. The
    survivors are merged per voxel of ``voxel_size_m``: the inverse-variance mean position, the
    uncertainty ``(sum over the voxel's pairs of 1 / sigma_pair^2)^-1/2`` (pairs taken as
    independent), the largest ``n_views`` and the label of the member with the smallest sigma.

    Raises:
        InputError: a pair names a view not in ``views``; duplicate view names.
    """
    _check_views(views)
    index = {v.name: i for i, v in enumerate(views)}
    for p in pairs:
        for name in (p.name_a, p.name_b):
            if name not in index:
                raise InputError(
                    f"fuse_points: pair ({p.name_a}, {p.name_b}) names an unknown view {name!r}"
                )
    ab = [(index[p.name_a], index[p.name_b]) for p in pairs]
    partners: dict[int, set[int]] = {i: set() for i in range(len(views))}
    for a, b in ab:
        partners[a].add(b)
        partners[b].add(a)
    looks = [
        _DepthLookup(p, views[a].intrinsics.width) for p, (a, _) in zip(pairs, ab, strict=True)
    ]
    parts = []
    for k, (p, (a, b)) in enumerate(zip(pairs, ab, strict=True)):
        if not len(p.points):
            continue
        local = {a, b} | partners[a] | partners[b]
        seen = np.zeros((len(p.points), len(views)), bool)
        seen[:, [a, b]] = True
        for j, (qa, qb) in enumerate(ab):
            if j == k or qa not in local or (qa, qb) == (a, b):
                continue
            ok = _consistent(p, views[a], views[qa], looks[j], config)
            seen[ok, qa] = True
            seen[ok, qb] = True
        n_views = seen.sum(1).astype(np.int32)
        keep = n_views >= config.min_views
        labels = np.column_stack([np.full(len(p.points), a, np.int32), p.instance])
        parts.append((p.points[keep], p.sigma[keep], labels[keep], n_views[keep], k))
    names = tuple(v.name for v in views)
    if not parts or not sum(len(q[0]) for q in parts):
        return FruitCloud(np.zeros((0, 3)), np.zeros(0), np.zeros((0, 2), np.int32),
                          np.zeros(0, np.int32), names)  # fmt: skip
    pts = np.concatenate([q[0] for q in parts])
    sig = np.concatenate([q[1] for q in parts])
    lab = np.concatenate([q[2] for q in parts])
    nv = np.concatenate([q[3] for q in parts])
    src = np.concatenate([np.full(len(q[0]), q[4], np.int64) for q in parts])
    if config.voxel_size_m is None:
        return FruitCloud(pts, sig, lab, nv, names)
    return _voxel_merge(pts, sig, lab, nv, src, config.voxel_size_m, names)


def _voxel_merge(pts, sig, lab, nv, src, size, names) -> FruitCloud:
    """Merge the points of each voxel (see :func:`fuse_points`)."""
    keys = np.floor((pts - pts.min(0)) / size).astype(np.int64)
    dims = keys.max(0) + 1
    flat = (keys[:, 0] * dims[1] + keys[:, 1]) * dims[2] + keys[:, 2]
    _, vox = np.unique(flat, return_inverse=True)
    vox = vox.ravel()
    m = int(vox.max()) + 1
    w = 1.0 / sig**2
    wsum = np.bincount(vox, weights=w, minlength=m)
    points = np.column_stack(
        [np.bincount(vox, weights=w * pts[:, d], minlength=m) / wsum for d in range(3)]
    )
    # One sigma per (voxel, pair): a pair's neighbouring pixels share their errors.
    _, grp = np.unique(vox * (int(src.max()) + 1) + src, return_inverse=True)
    grp = grp.ravel()
    g_n = np.bincount(grp)
    g_sig = np.bincount(grp, weights=sig) / g_n
    g_vox = np.zeros(len(g_n), np.int64)
    g_vox[grp] = vox
    sigma = np.bincount(g_vox, weights=1.0 / g_sig**2, minlength=m) ** -0.5
    n_views = np.zeros(m, np.int32)
    np.maximum.at(n_views, vox, nv)
    order = np.lexsort((sig, vox))
    first = order[np.r_[True, vox[order][1:] != vox[order][:-1]]]
    labels = np.empty((m, 2), np.int32)
    labels[vox[first]] = lab[first]
    return FruitCloud(points, sigma, labels, n_views, names)


def dense_fruit_cloud(
    views: Sequence[DenseView],
    config: DenseConfig,
    pairs: Sequence[tuple[int, int]] | None = None,
) -> FruitCloud:
    """The whole CPU path: :func:`select_pairs` (unless ``pairs`` is given), SGBM on every pair
    (:func:`masked_pair_points`) and :func:`fuse_points`."""
    _check_views(views)
    if not any(v.mask.any() for v in views):
        raise InputError(
            f"no fruit pixel in any of the {len(views)} keyframes' masks: nothing to match "
            "(check the segmentation)"
        )
    pairs = select_pairs(views, config) if pairs is None else list(pairs)
    if not pairs:
        raise InputError(
            f"no keyframe pair has a triangulation angle within {config.pair_angle_deg} deg at "
            "the fruits' depth; widen pair_angle_deg or give keyframes further apart"
        )
    matched = [masked_pair_points(views[a], views[b], config) for a, b in pairs]
    log.info(
        "dense: %d pairs, %d points before fusion",
        len(matched),
        sum(len(p.points) for p in matched),
    )
    return fuse_points(matched, views, config)


# --- a fruit's points against its outline fit --------------------------------------------------
def agreeing_points(
    residuals: np.ndarray, sigma: np.ndarray, gate_sigmas: float
) -> tuple[np.ndarray, np.ndarray]:
    """Which of a fruit's dense points agree with the surface its outlines give, and their
    sigmas as measured there.

    ``residuals`` (N,) metres from that surface (:func:`pomona.fit.spheroid_residuals`), ``sigma`` (N,) the
    points' stated sigmas, metres. SGBM's points of one fruit share an offset (on the video
    road's clips 2-25 times their stated sigmas, mostly inside the fruit near its outline),
    which is no noise that averages out over the points and, radial, is the fruit's size itself.
    So: the spread about zero of ``residuals / sigma`` (``1.4826 * median |z|``, never below
    1) scales the sigmas and a point agrees within ``gate_sigmas`` of its sigma so scaled; the
    agreeing points' measured sigma is their scatter about their median (the same statistic)
    times the stated sigma, combined with the median itself times ``sqrt(n)``: the points
    together know the surface no better than their shared offset. Returns the (N,) bool mask
    and the (M,) sigmas of the M agreeing points, metres."""
    r = np.asarray(residuals, dtype=np.float64)
    s = np.asarray(sigma, dtype=np.float64)
    if not len(r):
        return np.zeros(0, bool), np.zeros(0)
    factor = max(1.0, 1.4826 * float(np.median(np.abs(r) / s)))
    agree = np.abs(r) <= gate_sigmas * factor * s
    if not agree.any():
        return agree, np.zeros(0)
    ra, sa = r[agree], s[agree]
    offset = float(np.median(ra))
    scatter = max(1.0, 1.4826 * float(np.median(np.abs(ra - offset) / sa)))
    return agree, np.hypot(np.sqrt(len(ra)) * offset, scatter * sa)


def depth_range_from_points(
    points: np.ndarray,
    views: Sequence[DenseView],
    *,
    quantiles: tuple[float, float] = (0.02, 0.98),
    margin: float = 0.15,
) -> tuple[float, float]:
    """(near, far) depth of the fruits in metres from sparse 3D points (e.g. SfM's).

    The depths of the points that project into each view's fruit mask (all points in front of
    the camera where none does), their ``quantiles``, widened by ``margin`` (relative).

    Raises:
        InputError: points not (N, 3); no point in front of any view.
    """
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3 or not len(p):
        raise InputError(f"depth_range_from_points: expected (N, 3) points, got {p.shape}")
    masked, front_all = [], []
    for v in views:
        xc = v.to_cam(p)
        front = xc[:, 2] > 1e-6
        front_all.append(xc[front, 2])
        uv = np.rint(v.intrinsics.project(xc[front])).astype(np.int64)
        inside = (uv[:, 0] >= 0) & (uv[:, 0] < v.intrinsics.width)
        inside &= (uv[:, 1] >= 0) & (uv[:, 1] < v.intrinsics.height)
        z = xc[front, 2][inside]
        masked.append(z[v.mask[uv[inside, 1], uv[inside, 0]]])
    z = np.concatenate(masked)
    if not len(z):
        z = np.concatenate(front_all)
    if not len(z):
        raise InputError("depth_range_from_points: no point lies in front of any keyframe")
    lo, hi = np.quantile(z, quantiles)
    return float(lo * (1 - margin)), float(hi * (1 + margin))


def patchmatch_available() -> bool:
    """Whether pycolmap is installed with CUDA (its PatchMatch stereo needs it)."""
    try:
        import pycolmap  # cv2 is imported above: the order pycolmap needs
    except ImportError:
        return False
    return bool(getattr(pycolmap, "has_cuda", False))
