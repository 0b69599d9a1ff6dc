"""Metric scale of the video road from a reference ball of known diameter in the canopy.

A ball of a colour no fruit or leaf has (a painted sphere, a dyed tennis ball; default magenta)
and of a diameter the user gives (``pomona video ... --ball-mm D``) is found in every registered
keyframe (:func:`detect_ball`): pixels of the ball's hue, saturated and lit, in connected blobs
that are round (filling their enclosing circle); each blob's outline located to a fraction of a
pixel along radial profiles of a colour contrast that is linear in light (the component of the
linear RGB along the ball's hue: a pixel half ball, half background is half way between the two),
each profile's edge where it crosses the midpoint between the ball's inside and the profile's own
outside. The blobs of the keyframes are joined through the SfM poses (:func:`locate_ball`: the
pair of blobs whose triangulated centre the most keyframes' blobs agree with, by position and by
apparent size), and the ball's sphere fitted to its outlines in model units with the fruit's
outline-cone fit (:func:`pomona.video.outline.fit_outline_sphere` as a plain sphere: no shape
model, no size bounds): the sphere tangent to the viewing cone of its outline in every keyframe.

Scale = D / model diameter; its standard uncertainty the larger of the fit's covariance and the
spread of the diameters the keyframes imply one by one (each view's outline about the fitted
centre) over the square root of their number (:func:`ball_scale`).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Mapping
from dataclasses import dataclass

import cv2
import numpy as np

from pomona.errors import FitError, InputError
from pomona.segment2d import Instance
from pomona.video.outline import OutlineConfig, OutlineObservation, fit_outline_sphere
from pomona.video.scale import ScaleResult, srgb_to_linear, triangulate_point
from pomona.video.sfm import Reconstruction

log = logging.getLogger(__name__)

#: Ball colours by name: hue in degrees (0 red, 120 green, 240 blue), none a fruit's or a leaf's.
BALL_HUES_DEG: dict[str, float] = {"magenta": 300.0, "purple": 275.0, "blue": 225.0}


@dataclass(frozen=True)
class BallConfig:
    """Settings of the reference ball (:func:`detect_ball`, :func:`locate_ball`).

    Attributes:
        diameter_m: the ball's diameter, metres; None: no ball.
        color: the ball's colour, a name of :data:`BALL_HUES_DEG`.
        hue_tolerance_deg: a pixel's hue (OpenCV HSV of the sRGB image) within this of the
            colour's counts as the ball's.
        min_saturation, min_value: least HSV saturation and value (0-1) of a ball pixel (the
            shadowed side of a magenta ball stays above both; sky and bark do not reach them).
        min_area_px: least blob area, pixels.
        min_fill: least share of its enclosing circle a blob fills (a disc 1.0; a leaf across
            half of it still about 0.5).
        profile_step_px: sample spacing along the radial edge profiles, pixels.
        level_in_px, level_out_px: each profile's own inside and outside levels are read this
            far inside and outside its first edge, pixels (the edge located again at their
            midpoint, within ``level_in_px`` of the first).
        min_edge_points: least outline points for a blob to count as a candidate.
        max_candidates: candidates per keyframe (roundest first) :func:`locate_ball` pairs up.
        min_contrast: a profile counts when its outside lies below the ball's inside level by at
            least this share of the inside level's contrast.
        min_views: keyframes the ball must be found in.
        linear: locate the outline on linear RGB (a pixel half ball is half way in linear
            light); False: on the encoded values (a video codec mixes its chroma so). On the
            benchmark's mp4 videos (``benchmarks/DECISIONS.md``) neither is right throughout:
            scale errors linear -0.02 / +0.73 / +0.54 / +0.68 %, encoded -0.06 / -0.25 / -0.27 /
            -0.77 %; on their lossless frames linear +0.08 / +0.27 / +0.16 / +0.08 %.
        edge_px: an offset of the ball's outline that every keyframe shares, pixels (the video
            codec's chroma: on the benchmark's mp4 videos the ball's outline lay up to 0.11 px
            inside that of the same keyframes' lossless frames, 0.02 px outside on one); twice
            it over the ball's diameter in pixels joins the stated relative uncertainty.
        match_px, match_size: a keyframe's blob agrees with a triangulated ball when its centre
            lies within ``max(match_px, 0.25 * radius)`` pixels of the projected centre and its
            radius within this share of the predicted radius.
    """

    diameter_m: float | None = None
    color: str = "magenta"
    hue_tolerance_deg: float = 30.0
    min_saturation: float = 0.35
    min_value: float = 0.12
    min_area_px: int = 30
    min_fill: float = 0.45
    profile_step_px: float = 0.25
    min_contrast: float = 0.4
    level_in_px: float = 1.5
    level_out_px: float = 2.0
    min_edge_points: int = 8
    max_candidates: int = 4
    min_views: int = 3
    match_px: float = 3.0
    match_size: float = 0.3
    linear: bool = True
    edge_px: float = 0.1

    def __post_init__(self) -> None:
        d = self.diameter_m
        if d is not None and not (math.isfinite(d) and 0.01 <= d <= 1.0):
            raise InputError(f"ball diameter must be within 10-1000 mm, got {d * 1000:g} mm")
        if self.color not in BALL_HUES_DEG:
            raise InputError(
                f"unknown ball colour {self.color!r}; use one of {', '.join(BALL_HUES_DEG)}"
            )
        if self.min_views < 2:
            raise InputError(f"the ball needs at least 2 keyframes, got {self.min_views}")
        if not 0 < self.hue_tolerance_deg < 90 or not 0 < self.min_fill <= 1:
            raise InputError("ball hue_tolerance_deg must be in (0, 90), min_fill in (0, 1]")
        if not (self.level_in_px > 0 and self.level_out_px > 0) or self.max_candidates < 1:
            raise InputError("ball level_in_px, level_out_px must be > 0, max_candidates >= 1")
        if self.min_edge_points < 3:
            raise InputError(f"ball min_edge_points must be >= 3, got {self.min_edge_points}")


@dataclass(frozen=True, eq=False)
class BallDetection:
    """The ball (a candidate) in one image.

    Attributes:
        center_px: (2,) float64 the blob's centre, pixels (pixel centres at integers).
        radius_px: its enclosing circle's radius, pixels.
        edge_px: (N, 2) float64 sub-pixel outline points, pixels of the (distorted) image.
        fill: share of the enclosing circle the blob fills.
    """

    center_px: np.ndarray
    radius_px: float
    edge_px: np.ndarray
    fill: float


@dataclass(frozen=True, eq=False)
class BallFit:
    """The reference ball in the SfM model.

    Attributes:
        center: (3,) float64 model units.
        diameter: model units.
        diameter_std: its standard uncertainty, model units (the larger of the fit's covariance
            and the spread of the views' own diameters / sqrt(views), with ``edge_std``).
        fit_std, spread_std: the two, model units.
        edge_std: the shared outline offset's part (:attr:`BallConfig.edge_px`), model units;
            added to the larger of the two.
        views: image names the ball's outline was fitted in.
        rms_px: RMS outline residual, pixels.
    """

    center: np.ndarray
    diameter: float
    diameter_std: float
    fit_std: float
    spread_std: float
    edge_std: float
    views: tuple[str, ...]
    rms_px: float


# --- detection ---------------------------------------------------------------------------------
def _hue_direction(hue_deg: float) -> np.ndarray:
    """(3,) unit RGB direction of ``hue_deg`` in the plane normal to grey."""
    h = math.radians(hue_deg)
    e1 = np.array([2.0, -1.0, -1.0]) / math.sqrt(6.0)
    e2 = np.array([0.0, 1.0, -1.0]) / math.sqrt(2.0)
    return math.cos(h) * e1 + math.sin(h) * e2


def _contrast(image: np.ndarray, hue_deg: float, linear: bool = True) -> np.ndarray:
    """(H, W) float32: RGB along the hue's direction: linear RGB (linear in a pixel's share of
    the ball's light), or the encoded values (``linear`` False: as a video codec mixes chroma)."""
    x = srgb_to_linear(image) if linear else image.astype(np.float32) / 255.0
    return (x @ _hue_direction(hue_deg).astype(np.float32)).astype(np.float32)


def _colour_mask(image: np.ndarray, cfg: BallConfig) -> np.ndarray:
    hsv = cv2.cvtColor(image.astype(np.float32) / 255.0, cv2.COLOR_RGB2HSV)
    dh = np.abs((hsv[..., 0] - BALL_HUES_DEG[cfg.color] + 180.0) % 360.0 - 180.0)
    m = (dh <= cfg.hue_tolerance_deg) & (hsv[..., 1] >= cfg.min_saturation)
    m &= hsv[..., 2] >= cfg.min_value
    return cv2.morphologyEx(m.astype(np.uint8), cv2.MORPH_OPEN, np.ones((3, 3), np.uint8)) > 0


def detect_ball(image: np.ndarray, cfg: BallConfig = BallConfig()) -> tuple[BallDetection, ...]:
    """The ball candidates in an (H, W, 3) uint8 RGB image, roundest first."""
    img = np.asarray(image)
    if img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != 3:
        raise InputError(f"detect_ball needs an (H, W, 3) uint8 RGB image, got {img.shape}")
    mask = _colour_mask(img, cfg)
    n, labels, stats, _ = cv2.connectedComponentsWithStats(mask.astype(np.uint8), connectivity=8)
    contrast = None
    out = []
    for k in range(1, n):
        area = int(stats[k, cv2.CC_STAT_AREA])
        if area < cfg.min_area_px:
            continue
        blob = labels == k
        pts = cv2.findNonZero(blob.astype(np.uint8))
        (cx, cy), r = cv2.minEnclosingCircle(pts)
        r = float(r) + 0.5
        fill = area / (math.pi * r * r)
        if fill < cfg.min_fill:
            continue
        if contrast is None:
            contrast = _contrast(img, BALL_HUES_DEG[cfg.color], cfg.linear)
        c = np.array([cx, cy], float)
        edge = _edge_points(contrast, blob, c, r, cfg)
        if len(edge) >= cfg.min_edge_points:
            out.append(BallDetection(c, r, edge, float(fill)))
    return tuple(sorted(out, key=lambda d: -d.fill))


def _crossing(prof: np.ndarray, s: np.ndarray, mid: np.ndarray, ok: np.ndarray):
    """Per profile the first radius where it falls below ``mid`` (linear between samples), and
    which profiles have one."""
    below = prof < mid[:, None]
    first = np.argmax(below, axis=1)
    ok = ok & below.any(axis=1) & (first > 0)
    k = np.clip(first, 1, len(s) - 1)
    rows = np.arange(len(prof))
    a, b = prof[rows, k - 1], prof[rows, k]
    a = np.where(np.isfinite(a), a, mid)
    frac = np.clip((a - mid) / np.where(a - b > 1e-9, a - b, 1.0), 0.0, 1.0)
    return s[k - 1] + frac * (s[1] - s[0]), ok


def _sample(prof: np.ndarray, s: np.ndarray, at: np.ndarray) -> np.ndarray:
    """Each profile's value at radius ``at`` (linear between samples, clamped to the ends)."""
    x = np.clip((at - s[0]) / (s[1] - s[0]), 0, len(s) - 1.000001)
    i = np.floor(x).astype(int)
    f = x - i
    rows = np.arange(len(prof))
    return (1 - f) * prof[rows, i] + f * prof[rows, np.minimum(i + 1, len(s) - 1)]


def _edge_points(contrast, blob, c, r, cfg: BallConfig) -> np.ndarray:
    """Sub-pixel outline points of the blob: along rays from ``c``, where the contrast crosses
    the midpoint between the ball's inside (the blob's median) and the profile's outside."""
    h, w = contrast.shape
    inside = float(np.median(contrast[blob]))
    n_rays = max(24, int(2 * math.pi * r))
    ang = 2 * math.pi * (np.arange(n_rays) + 0.5) / n_rays
    d = np.stack([np.cos(ang), np.sin(ang)], axis=1)
    s = np.arange(0.4 * r, r + 4.0, cfg.profile_step_px)
    P = c + s[None, :, None] * d[:, None, :]
    ok = np.all(
        (P[..., 0] >= 0) & (P[..., 0] <= w - 1) & (P[..., 1] >= 0) & (P[..., 1] <= h - 1), 1
    )
    P = P.astype(np.float32)
    prof = cv2.remap(contrast, P[..., 0], P[..., 1], cv2.INTER_LINEAR)
    outside = prof[:, -4:].mean(axis=1)
    span = inside - outside
    ok &= (span > cfg.min_contrast * max(abs(inside), 1e-6)) & (prof[:, 0] > outside + 0.5 * span)
    rad, ok = _crossing(prof, s, outside + 0.5 * span, ok)
    # Again with each profile's own inside and outside levels next to its edge (the ball's
    # shading falls towards its limb; the background differs all round).
    ins = _sample(prof, s, rad - cfg.level_in_px)
    outs = _sample(prof, s, rad + cfg.level_out_px)
    ok &= ins - outs > cfg.min_contrast * max(abs(inside), 1e-6)
    near = np.abs(s[None, :] - rad[:, None]) <= cfg.level_in_px
    masked = np.where(near, prof, np.inf)  # outside the window: never below the midpoint
    rad2, ok2 = _crossing(masked, s, 0.5 * (ins + outs), ok)
    ok &= ok2
    rad = np.where(ok, rad2, rad)
    pts = c + rad[:, None] * d
    return pts[ok]


# --- the ball in the model ---------------------------------------------------------------------
def _pinhole_px(rec: Reconstruction, uv: np.ndarray) -> np.ndarray:
    """Pixels of the undistorted pinhole image (the outline fit's) of distorted pixels ``uv``."""
    c = rec.intrinsics
    xn = rec.undistort(uv)
    return np.stack([c.fx * xn[:, 0] + c.cx, c.fy * xn[:, 1] + c.cy], axis=1)


def _hypothesis(rec, cands, a, b, cfg: BallConfig):
    """Views agreeing with the ball triangulated from candidates ``a`` and ``b`` ((name, k))."""
    Ps = np.array([rec.cam_from_world[n] for n, _ in (a, b)])
    xn = np.array([rec.undistort(cands[n][k].center_px[None])[0] for n, k in (a, b)])
    X = triangulate_point(Ps, xn)
    f = rec.intrinsics.fx
    depth_a = (Ps[0][:, :3] @ X + Ps[0][:, 3])[2]
    if not np.all([(P[:, :3] @ X + P[:, 3])[2] > 0 for P in Ps]):
        return {}, X, 0.0
    R = depth_a * cands[a[0]][a[1]].radius_px / f  # ball radius, model units (about)
    chosen = {}
    for n, ds in cands.items():
        P = rec.cam_from_world[n]
        z = (P[:, :3] @ X + P[:, 3])[2]
        if z <= R or not ds:
            continue
        uv = rec.project(n, X[None])[0]
        r_pred = f * R / z
        err = [np.linalg.norm(d.center_px - uv) for d in ds]
        k = int(np.argmin(err))
        size_ok = abs(ds[k].radius_px - r_pred) <= cfg.match_size * r_pred
        if err[k] <= max(cfg.match_px, 0.25 * r_pred) and size_ok:
            chosen[n] = k
    return chosen, X, R


def locate_ball(
    rec: Reconstruction, detections: Mapping[str, tuple[BallDetection, ...]], cfg: BallConfig
) -> dict[str, BallDetection]:
    """Per registered image its detection of the one ball the most keyframes agree on (a
    triangulation from every pair of candidates in two images, the largest agreeing set); empty
    when fewer than ``cfg.min_views`` keyframes agree."""
    cands = {
        n: ds[: cfg.max_candidates]
        for n, ds in detections.items()
        if n in rec.cam_from_world and ds
    }
    flat = [(n, k) for n, ds in cands.items() for k in range(len(ds))]
    best: dict[str, int] = {}
    for i, a in enumerate(flat):
        for b in flat[i + 1 :]:
            if a[0] == b[0]:
                continue
            chosen, _, _ = _hypothesis(rec, cands, a, b, cfg)
            if len(chosen) > len(best):
                best = chosen
    if len(best) < cfg.min_views:
        return {}
    return {n: cands[n][k] for n, k in best.items()}


def fit_ball(
    rec: Reconstruction, found: Mapping[str, BallDetection], edge_px: float = 0.0
) -> BallFit:
    """The ball's sphere in model units: tangent to the viewing cones of its outlines
    (``edge_px``: an outline offset all views share, pixels, added to the diameter's std as
    ``2 * edge_px`` over its median diameter in pixels).

    Raises:
        FitError: the outlines fit no sphere (too few views with an outline, parallel rays).
    """
    names = [n for n in rec.names if n in found]
    # The fit's step sizes are in metres: work in a frame where the ball is ~1.5 units away.
    centers = np.array([rec.center(n) for n in names])
    Ps = np.array([rec.cam_from_world[n] for n in names])
    xn = np.array([rec.undistort(found[n].center_px[None])[0] for n in names])
    X0 = triangulate_point(Ps, xn)
    k = 1.5 / float(np.median(np.linalg.norm(centers - X0, axis=1)))
    obs = [
        OutlineObservation(
            np.concatenate([rec.cam_from_world[n][:, :3], k * rec.cam_from_world[n][:, 3:]], 1),
            rec.intrinsics,
            boundary_px=_pinhole_px(rec, found[n].edge_px),
        )
        for n in names
    ]
    fit = fit_outline_sphere(obs, _SPHERE_FIT)
    spread = _view_spread(obs, fit.views_used, fit.center, k)
    d_fit = fit.diameter_std / k
    diameter = fit.diameter / k
    depth = [(o.cam_from_world[:, :3] @ fit.center + o.cam_from_world[:, 3])[2] for o in obs]
    d_px = rec.intrinsics.fx * fit.diameter / float(np.median(depth))
    shared = 2.0 * edge_px / d_px * diameter
    return BallFit(
        center=fit.center / k,
        diameter=diameter,
        diameter_std=float(np.hypot(np.nanmax([d_fit, spread]), shared)),
        fit_std=d_fit,
        spread_std=spread,
        edge_std=shared,
        views=tuple(names[i] for i in fit.views_used),
        rms_px=fit.rms_px,
    )


# A plain sphere: no shape model, no size bounds (model units), no centre shape term.
_SPHERE_FIT = OutlineConfig(
    model="sphere",
    sphere_bias=1.0,
    sphere_std=0.0,
    center_shape_std=0.0,
    diameter_range_m=(1e-6, 1e6),
    min_views=2,
)


def _view_spread(obs, used, center, k) -> float:
    """Standard error of the diameter from the views one by one: each view's outline rays about
    the fitted centre give it a radius (median of ``|c - e| sin(angle)``); their spread over
    sqrt(views), model units."""
    radii = []
    for i in used:
        o = obs[i]
        R, t = o.cam_from_world[:, :3], o.cam_from_world[:, 3]
        eye = -R.T @ t
        c = o.intrinsics
        px = o.boundary_px
        rays = np.stack([(px[:, 0] - c.cx) / c.fx, (px[:, 1] - c.cy) / c.fy, np.ones(len(px))], 1)
        rays = rays @ R  # R^T ray
        rays /= np.linalg.norm(rays, axis=1, keepdims=True)
        w = center - eye
        D = np.linalg.norm(w)
        sin_t = np.linalg.norm(np.cross(rays, w / D), axis=1)
        radii.append(float(np.median(D * sin_t)))
    if len(radii) < 2:
        return float("nan")
    return float(2 * np.std(radii, ddof=1) / math.sqrt(len(radii)) / k)


def ball_scale(
    rec: Reconstruction,
    detections: Mapping[str, tuple[BallDetection, ...]],
    cfg: BallConfig,
) -> tuple[ScaleResult, BallFit | None]:
    """Metric scale of ``rec`` from the reference ball (``source="ball"``; the world frame the
    model's, scaled), and the ball's fit; ``source="none"`` with a warning when no diameter was
    given or the ball was not found in ``cfg.min_views`` keyframes."""
    if cfg.diameter_m is None:
        return ScaleResult(source="none"), None
    found = locate_ball(rec, detections, cfg)
    n_seen = sum(bool(ds) for n, ds in detections.items() if n in rec.cam_from_world)
    if not found:
        why = (
            f"reference ball ({cfg.color}, {1000 * cfg.diameter_m:g} mm) not found: "
            f"{cfg.color} round blobs in {n_seen} registered keyframe(s), fewer than "
            f"{cfg.min_views} agreeing on one ball"
        )
        log.warning("%s", why)
        return ScaleResult(source="none", warning=why), None
    try:
        fit = fit_ball(rec, found, cfg.edge_px)
    except (FitError, InputError) as exc:
        why = f"reference ball seen in {len(found)} keyframes but its outlines fit no sphere: {exc}"
        log.warning("%s", why)
        return ScaleResult(source="none", warning=why), None
    scale = cfg.diameter_m / fit.diameter
    std = scale * fit.diameter_std / fit.diameter
    T = np.eye(4)
    T[:3, :3] *= scale
    record = {
        "diameter_mm": 1000.0 * cfg.diameter_m,
        "color": cfg.color,
        "diameter_model": fit.diameter,
        "diameter_std_model": fit.diameter_std,
        "fit_std_model": fit.fit_std,
        "spread_std_model": fit.spread_std,
        "edge_std_model": fit.edge_std,
        "metres_per_unit": scale,
        "std": std,
        "rms_px": fit.rms_px,
        "keyframes": list(fit.views),
    }
    warning = None
    if len(fit.views) < 2 * cfg.min_views:
        warning = f"reference ball fitted in {len(fit.views)} keyframes only"
    result = ScaleResult(
        source="ball",
        metres_per_unit=scale,
        std=std,
        relative_std=std / scale,
        world_from_model=T,
        warning=warning,
        ball=record,
        ball_sphere=(fit.center, fit.diameter),
    )
    return result, fit


# --- the ball is no fruit ----------------------------------------------------------------------
def without_ball(
    instances: Mapping[str, tuple[Instance, ...]],
    discs: Mapping[str, tuple[np.ndarray, float]],
    share: float = 0.5,
) -> tuple[dict[str, tuple[Instance, ...]], int]:
    """``instances`` less those with ``share`` or more of their pixels in the ball's disc of
    their image (``discs``: name -> (centre px, radius px)). Returns them and how many went."""
    out, dropped = {}, 0
    for name, insts in instances.items():
        if name not in discs:
            out[name] = tuple(insts)
            continue
        (cx, cy), r = discs[name]
        keep = []
        for inst in insts:
            v, u = np.nonzero(inst.mask)
            inside = (u - cx) ** 2 + (v - cy) ** 2 <= (r + 1.5) ** 2
            if len(u) and inside.mean() >= share:
                dropped += 1
            else:
                keep.append(inst)
        out[name] = tuple(keep)
    return out, dropped


def ball_discs(
    rec: Reconstruction, center: np.ndarray, diameter: float
) -> dict[str, tuple[np.ndarray, float]]:
    """Per registered image the ball's projected disc (centre px, radius px, distorted image) of
    the ball ``(center, diameter)`` in model units."""
    out = {}
    for n in rec.names:
        P = rec.cam_from_world[n]
        z = (P[:, :3] @ center + P[:, 3])[2]
        if z <= diameter:
            continue
        uv = rec.project(n, center[None])[0]
        if np.all(np.isfinite(uv)):
            out[n] = (uv, float(rec.intrinsics.fx * 0.5 * diameter / z))
    return out


def instances_without_ball(instances, rec: Reconstruction, keyframes, scale: ScaleResult):
    """The keyframes' fruit instances (by keyframe name) less those in the fitted ball's disc
    (``scale.ball_sphere``; ``keyframes``: names and image files); unchanged without a ball."""
    if scale.ball_sphere is None:
        return instances
    discs = ball_discs(rec, *scale.ball_sphere)
    by_name = {
        n: discs[f] for n, f in zip(keyframes.names, keyframes.files, strict=True) if f in discs
    }
    out, n = without_ball(instances, by_name)
    if n:
        log.info("%d instance(s) of the reference ball set aside (no fruit)", n)
    return out


__all__ = [
    "BALL_HUES_DEG",
    "BallConfig",
    "BallDetection",
    "BallFit",
    "ball_discs",
    "ball_scale",
    "detect_ball",
    "fit_ball",
    "instances_without_ball",
    "locate_ball",
    "without_ball",
]
