"""Outline fitting: the fruit's outline and what it says at the distance its interior depth gives.

The free edges of the mask bound the cone of rays tangent to the fruit
(:func:`pomona.rgbd.cone.fit_silhouette`), giving ``sin(alpha) = R / D``. Every depth pixel well
inside the silhouette then gives the centre distance ``D`` on its own: a ray at angle ``theta``
from the cone's axis meets a sphere of centre distance ``D`` at ``s = D (cos(theta) -
sqrt(sin^2(alpha) - sin^2(theta)))``. The median over the interior pixels is robust to flying
pixels and holes (the edge pixels, where time-of-flight sensors are worst, are never used), and
the outline comes from the colour image, whose edges are sharp. Units: metres and radians; camera
frame (OpenCV).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np
from scipy.special import logsumexp

from pomona._jit import median, njit
from pomona.camera import CameraIntrinsics
from pomona.errors import PomonaError
from pomona.fit.sphere import distances
from pomona.records import size_confidence
from pomona.rgbd.cone import SilhouetteFit, fit_silhouette
from pomona.rgbd.estimate import FruitEstimate
from pomona.rgbd.sizing_config import SizingConfig
from pomona.stats import robust_sigma, robust_sigma_about

log = logging.getLogger(__name__)

__all__ = [
    "OutlineReading",
    "implausible_aspect",
    "one_surface",
    "outline_only",
    "outline_reading",
    "tall_doubt",
    "tall_probability",
    "usable_silhouette",
]


@dataclass(frozen=True)
class OutlineReading:
    """What the outline and the interior depth say: centre (3,), radius (the outline's mean),
    its standard error, and the diameter across the stem axis; metres (:func:`outline_reading`)."""

    center: np.ndarray
    radius: float
    radius_se: float
    diameter: float


def outline_reading(
    sil: SilhouetteFit,
    mask: np.ndarray,
    depth_m: np.ndarray,
    intrinsics: CameraIntrinsics,
    cfg: SizingConfig,
) -> OutlineReading | None:
    """The outline's size at the distance the interior depth gives; None outside the prior."""
    dd = _distance_from_depth(sil, mask, depth_m, intrinsics, cfg.core_fraction)
    if dd is None:
        return None
    dist, dist_se, _n = dd
    # The radius a sphere fit would see: the outline's mean (width and height).
    t_m = math.sqrt(float(sil.tan_axes[0] * sil.tan_axes[1]))
    r = dist * t_m / math.sqrt(1.0 + t_m**2)
    f_px = 0.5 * (intrinsics.fx + intrinsics.fy)
    tan_se = math.hypot(sil.tan_radius_std * f_px, cfg.silhouette_floor)
    r_se = math.hypot(r * dist_se / dist, dist * tan_se / f_px)
    # Where the outline's own centre and the sphere's disagree, either may be right: the radius
    # is in doubt by what the choice makes to it (a short arc's radius follows its centre).
    r_se = math.hypot(r_se, cfg.center_doubt * dist * abs(sil.center_doubt) / math.sqrt(1 + t_m**2))
    # Maximum cross-section: the outline's width across the stem axis, or its largest width
    # (an oblate fruit at any orientation shows its equator as its outline's major axis).
    t_w = sil.tan_axes[0]
    if cfg.largest_width:
        big, small = max(sil.tan_axes), min(sil.tan_axes)
        t_w = big - cfg.minor_weight * (big - small)
    across = t_w / math.sqrt(1.0 + t_w**2)
    rmin, rmax = cfg.prior.radius_bounds
    if not rmin <= r <= rmax:
        return None
    return OutlineReading(sil.axis * dist, r, r_se, 2.0 * dist * across)


def tall_doubt(sil: SilhouetteFit, cfg: SizingConfig, f_px: float) -> float:
    """The RMS error, as a share of the reading, of the largest-width diameter
    ``big - minor_weight (big - small)`` of outline ``sil`` (``f_px``: the focal length, pixels)
    when the fruit's equator may be its outline's minor axis (a tall fruit, with the probability
    :func:`tall_probability` gives) or its major (a flat one)."""
    big, small = float(max(sil.tan_axes)), float(min(sil.tan_axes))
    # The axes' ratio is known to the fit's own error and a mask edge's on either axis.
    sigma = math.hypot(
        math.sqrt(2.0) * sil.tan_radius_std / sil.tan_radius,
        cfg.mask_edge_px / max(sil.tan_radius * f_px, 1.0),
    )
    p = tall_probability(big / small, sigma, cfg.silhouette.aspect_prior)
    w = cfg.minor_weight
    rms = (big - small) * math.sqrt(p * (1.0 - w) ** 2 + (1.0 - p) * w**2)
    return rms / (big - w * (big - small))


_ASPECT_Z = np.linspace(-4.0, 4.0, 81)  # the aspect prior's grid, in its sigmas
_COS_VIEW = (np.arange(200) + 0.5) / 200  # cosines of the view off the stem, any orientation


def tall_probability(ratio: float, ratio_sigma: float, aspect_prior: tuple[float, float]) -> float:
    """The probability that a fruit whose outline's axes are ``ratio`` >= 1 to one (their log
    known to ``ratio_sigma``) is taller along its stem than wide, for a fruit of revolution
    whose height / width is log-normal ``aspect_prior`` ((mean, sigma) of its log) and whose
    stem points in any direction. Such a fruit's outline always shows its equator as one axis;
    the other, the stem's, is ``sqrt(u^2 + k^2 (1 - u^2))`` of it at aspect ``k``, ``u`` the
    cosine of the view off the stem: the minor axis for a tall fruit, the major for a flat one.
    The prior and the views are summed on a grid (81 aspects, 200 views): a ``ratio_sigma``
    under about 0.001 reads the grid's points rather than the prior (at ratio 1.1 on the apple
    prior: 0.16 at 0.01, 0.15 at 0.001, 0.12 at 0.0001).
    """
    mu, sd = aspect_prior
    log_k = mu + sd * _ASPECT_Z
    prior = np.exp(-0.5 * _ASPECT_Z**2)
    k = np.exp(log_k)[:, None]
    u = _COS_VIEW[None, :]
    seen = 0.5 * np.log(u**2 + k**2 * (1.0 - u**2))  # log of the stem axis over the equator
    x, s = math.log(max(ratio, 1.0)), max(ratio_sigma, 1e-6)
    # The outline's ratio is major over minor: |seen|, its noise folded likewise.
    like = np.exp(-0.5 * ((x - np.abs(seen)) / s) ** 2) + np.exp(
        -0.5 * ((x + np.abs(seen)) / s) ** 2
    )
    per_k = prior * like.mean(axis=1)
    total = float(per_k.sum())
    if not total > 0:
        # Every likelihood underflowed (a ratio many of its sigmas from any the prior gives):
        # the same posterior in logs, where the likeliest aspects still win.
        log_like = np.logaddexp(
            -0.5 * ((x - np.abs(seen)) / s) ** 2, -0.5 * ((x + np.abs(seen)) / s) ** 2
        )
        log_post = -0.5 * _ASPECT_Z**2 + logsumexp(log_like, axis=1)
        if not np.isfinite(log_post).any():
            return float(prior[log_k > 0].sum() / prior.sum())
        post = np.exp(log_post - log_post.max())
        return float(post[log_k > 0].sum() / post.sum())
    return float(per_k[log_k > 0].sum() / total)


def _distance_from_depth(
    sil: SilhouetteFit,
    mask: np.ndarray,
    depth_m: np.ndarray,
    intrinsics: CameraIntrinsics,
    core_fraction: float,
    tan_alpha: float | None = None,
) -> tuple[float, float, int] | None:
    """Centre distance D (m), its standard error (m) and the pixel count, from interior depth, for
    a sphere whose cone has half-angle ``atan(tan_alpha)`` (default: the outline's half-width
    across the stem, which for a fruit hanging stem up is also its depth-wise half-extent)."""
    t_a = float(sil.tan_axes[0]) if tan_alpha is None else float(tan_alpha)
    sin_a = t_a / math.sqrt(1.0 + t_a**2)
    d_est = _centre_distances(
        np.ascontiguousarray(mask),
        np.ascontiguousarray(depth_m, dtype=np.float64),
        intrinsics.fx,
        intrinsics.fy,
        intrinsics.cx,
        intrinsics.cy,
        np.asarray(sil.axis, dtype=np.float64),
        sin_a,
        core_fraction,
    )
    if len(d_est) < 3:
        return None
    med = float(median(d_est))
    mad = float(robust_sigma_about(d_est, med))
    return med, mad * math.sqrt(math.pi / 2) / math.sqrt(len(d_est)), len(d_est)


@njit
def _centre_distances(mask, depth, fx, fy, cx, cy, axis, sin_a, core_fraction):
    """The centre distance (m) each interior pixel's depth gives for a sphere whose tangent cone
    has axis ``axis`` (3,) and half-angle ``asin(sin_a)``: along the pixel's ray, at angle
    ``t`` off the axis, the front surface lies at ``D (cos t - sqrt(sin_a^2 - sin^2 t))``.
    The core pixels are those with ``sin t`` under ``core_fraction`` of ``sin_a`` (under 0.9 of
    it when fewer than three are); an empty array when fewer than three pixels have depth or
    lie in either core."""
    h, w = mask.shape
    n = 0
    for v in range(h):
        for u in range(w):
            z = depth[v, u]
            if mask[v, u] and np.isfinite(z) and z > 0:
                n += 1
    dist = np.empty(n)
    sin_t = np.empty(n)
    cos_t = np.empty(n)
    k = 0
    for v in range(h):
        for u in range(w):
            z = depth[v, u]
            if not (mask[v, u] and np.isfinite(z) and z > 0):
                continue
            x, y = (u - cx) / fx, (v - cy) / fy
            norm = math.sqrt(x * x + y * y + 1.0)
            dist[k] = z * norm  # along the ray
            c = (x * axis[0] + y * axis[1] + axis[2]) / norm
            c = min(max(c, -1.0), 1.0)
            cos_t[k], sin_t[k] = c, math.sqrt(1.0 - c * c)
            k += 1
    if n < 3:
        return np.empty(0)
    for frac in (core_fraction, 0.9):
        core = sin_t < frac * sin_a
        m = np.count_nonzero(core)
        if m >= 3:
            out = np.empty(m)
            j = 0
            for i in range(n):
                if core[i]:
                    out[j] = dist[i] / (cos_t[i] - math.sqrt(sin_a * sin_a - sin_t[i] ** 2))
                    j += 1
            return out
    return np.empty(0)


def implausible_aspect(sil: SilhouetteFit, cfg: SizingConfig) -> bool:
    """Whether the outline's height / width lies beyond ``cfg.aspect_sigmas`` of the fruit
    aspect prior (log-normal, ``cfg.silhouette.aspect_prior``). With ``cfg.aspect_any_angle``,
    whether its axes' ratio is beyond any a fruit within those sigmas shows at some
    orientation: a fruit of aspect ``k`` shows its axes in a ratio between 1 and ``k`` (or
    ``1 / k``), so a flat fruit lying on its side is taller than wide in the image."""
    mu, sigma = cfg.silhouette.aspect_prior
    log_ratio = math.log(sil.tan_axes[1] / sil.tan_axes[0])
    if cfg.aspect_any_angle:
        return abs(log_ratio) > abs(mu) + cfg.aspect_sigmas * sigma
    return abs(log_ratio - mu) > cfg.aspect_sigmas * sigma


def one_surface(points: np.ndarray, cfg: SizingConfig) -> bool:
    """Whether (N, 3) points could be one fruit's seen surface: their distances from the camera
    spread (1.4826 MAD) over less than the largest admissible radius."""
    dist = distances(points, np.zeros(3))
    spread = float(robust_sigma(dist)) if len(dist) else np.inf
    return spread < cfg.prior.radius_bounds[1]


def usable_silhouette(
    mask: np.ndarray,
    depth_m: np.ndarray,
    intrinsics: CameraIntrinsics,
    occupied: np.ndarray | None,
    color: np.ndarray | None,
    cfg: SizingConfig,
    center_prior: tuple[np.ndarray, float] | None = None,
    check_aspect: bool = False,
) -> SilhouetteFit | None:
    """The fruit's outline (:func:`pomona.rgbd.cone.fit_silhouette`) where it can be a fruit's,
    else None (too little of it free, or see below).

    ``center_prior`` (direction (3,), sigma): a prior on the outline's centre, the direction of
    the fruit's sphere (a sphere's tangent cone has its axis through the centre; see
    :func:`pomona.rgbd.fusion.center_prior`): an outline half hidden leaves its centre and
    radius loosely fixed along the hidden side, the fruit's depth points do not.
    ``check_aspect``: reject an outline no fruit has (:func:`implausible_aspect`), where the
    depth can size the fruit instead (a sphere on points that are one surface)."""
    if not cfg.use_silhouette:
        return None
    try:
        sil = fit_silhouette(
            mask,
            intrinsics,
            depth_m,
            occupied=occupied,
            color=color if cfg.snap_edges else None,
            center_prior=center_prior,
            config=cfg.silhouette,
        )
    except PomonaError as exc:
        log.debug("silhouette fit failed: %s", exc)
        return None
    if check_aspect and implausible_aspect(sil, cfg):
        # An outline no fruit has (its free edges run along a neighbour or a leaf the mask ran
        # onto) would place the fruit a centimetre or more off: the depth sizes it (where the
        # depth is one surface; else the outline is all there is to place the fruit by).
        log.debug("silhouette rejected: aspect %.2f", sil.tan_axes[1] / sil.tan_axes[0])
        return None
    if sil.visible_fraction < 0.5 * sil.free_fraction:
        # Most of the outline is free, yet the fit says most of the fruit is hidden: the free
        # edges are not a fruit's limb (a fruit cut by the image border, a wrong mask).
        log.debug(
            "silhouette rejected: visible %.2f < half the free fraction %.2f",
            sil.visible_fraction,
            sil.free_fraction,
        )
        return None
    return sil


def outline_only(sil: SilhouetteFit, n_points: int, cfg: SizingConfig) -> FruitEstimate:
    """A sphere of the prior's middle size (uncertain by a quarter of its range) whose outline
    is ``sil``: on the cone's axis at the distance where it subtends the cone (the circle fit's,
    which needs no prior on the outline's shape)."""
    rmin, rmax = cfg.prior.radius_bounds
    r, r_std = 0.5 * (rmin + rmax), 0.25 * (rmax - rmin)
    dist = r * math.sqrt(1.0 + sil.tan_radius**2) / sil.tan_radius
    diam, d_std = 2.0 * r, 2.0 * r_std
    return FruitEstimate(
        center=sil.axis * dist,
        diameter=float(diam),
        diameter_std=float(d_std),
        center_std=np.full(3, dist * r_std / r),
        visible_fraction=float(sil.visible_fraction),
        confidence=float(size_confidence(d_std, diam)),
        method="silhouette+size",
        n_points=n_points,
        silhouette=sil,
        depth_free=True,
    )
