"""A fruit's size and centre from its outlines in calibrated views: the body tangent to every
viewing cone.

A fruit is a near-sphere. In a calibrated view its true silhouette is the image of the cone from
the camera centre ``e`` tangent to it: for a sphere ``(c, r)`` a boundary pixel's ray ``d`` lies on
that cone when the angle between ``d`` and ``c - e`` equals ``asin(r / |c - e|)``. So the centre
and radius follow from the outlines in several views, with no texture at all.

Outline pixels are the cracks of a binary mask: the midpoints between a mask pixel and a
4-neighbour outside it (sub-pixel: the true edge crosses between the two pixel centres). Cracks are
only made between two pixels of the image, so where a mask touches the image border (the fruit goes
on out of the picture) no outline is taken there; nor against pixels an observation marks as
known occluders (the masks of fruits nearer the camera). Given the view's colour
(:attr:`OutlineObservation.color`) the free cracks are first moved onto the colour edge near them
(:attr:`OutlineConfig.edges`, :mod:`pomona.video.edges`): a segmenter's mask edge lies off the
limb by half a pixel or more.

Occlusion by leaves or neighbouring fruit only ever cuts the visible mask *inside* the true
silhouette. The fit uses that asymmetry: the residual ``e`` of a crack is its angular distance from
the cone in pixels, positive outside; a crack more than ``limb_k`` robust sigmas inside is taken as
an occlusion edge (not the limb) and drops out, while outside the cone residuals stay quadratic up
to ``outside_px`` (only a segmenter's bleed puts a mask outside its fruit), and this limb / non-limb
classification is iterated with the fit, its scale annealed from ``start_scale_px`` down.

Method: an initial sphere from the views' smallest enclosing cones (the point nearest their axes,
linear, and the median radius they imply: an enclosing cone is the silhouette or a little inside);
iteratively reweighted least squares (damped Gauss-Newton) over ``(c, r)`` on all views jointly. Apples are not spheres: a sphere tangent to a flattened apple's outlines falls
several millimetres short of its equator (the EU size, the maximum cross-section diameter), and
one of a tall apple exceeds it. So by default (``model="spheroid"``) the sphere is refined into a
spheroid (ellipsoid of revolution about the stem axis: centre, equatorial and polar semi-axes,
axis; a Gaussian prior on log(height / width) as real apples have) from three starting axes, and
the maximum cross-section diameter is its equator, ``2 a`` (the models: :mod:`pomona.video.cones`).
Starting modes are ranked by their robust cost with each view's residuals about their own median
(a mask one pixel too large in one view and too small in the next must not pass for a prolate
fruit). Dense surface points (metres, with a sigma each) join the same least squares as their
distances from the surface over their sigmas.

Uncertainty (``covariance``, ``center_std``, ``diameter_std``): the Gauss-Newton covariance at the
solution with the residuals' robust sigma (never below the pixel quantisation, ``1/sqrt(12)``
px), widened to the sandwich estimate clustered by view (corrected for few views) where the views
disagree more than their pixels do (masks too large or small, poses a little off); multiplied
where the limb misfit says occlusion edges were taken for limb; plus the spread of the
spheroid's near-equal modes and shape-model terms for what a spheroid cannot represent (taper,
cavities, a lopsided body), growing as less of the outline is limb (see :class:`OutlineConfig`).

Synthetic apples A-D (``pomona.synth``, 480x270 keyframes, fruits 16-25 px across, true masks and
poses, 12 scenes): a sphere tangent to the outlines is about 7 % small on average as the maximum
cross-section (B, flattened, 16 %; A and D 7 %; C, tall and tapered, 1 % large); the spheroid's
equator is 0.4 % large on average (corrected by ``spheroid_bias``), diameter RMSE 0.55-0.6 mm for
fruits seen mostly whole, 0.7-0.8 mm for those seen in 5+ views with half of them visible or more;
error / stated std RMS 0.73-0.87, 99 % within 2 std.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass, field, replace

import numpy as np

from pomona.camera import CameraIntrinsics
from pomona.errors import FitError, InputError
from pomona.stats import robust_sigma_about
from pomona.video.cones import OutlineData, SphereModel, SpheroidModel, initial_sphere
from pomona.video.edges import EdgeSnapConfig, snap_outline

log = logging.getLogger(__name__)

__all__ = [
    "OutlineConfig",
    "OutlineObservation",
    "OutlineSphere",
    "fit_outline_sphere",
    "levenberg_marquardt",
    "limb_coverage",
    "limb_sigma",
    "limb_weights",
    "mask_outline",
    "stacked_views",
]

_QUANT_PX = 1.0 / math.sqrt(12.0)
_MODELS = ("spheroid", "sphere")


@dataclass(frozen=True)
class OutlineConfig:
    """Settings of :func:`fit_outline_sphere`.

    Attributes:
        model: "spheroid" (default: the maximum cross-section of a spheroid about the stem axis)
            or "sphere" (the outline sphere's diameter times ``sphere_bias``).
        start_scale_px: robust scale (pixels) of the first reweighting round; it halves each round
            down to the residuals' own robust sigma.
        loss_scale_px: least robust scale (pixels): residuals within ``limb_k`` times it are never
            set aside (the masks' own pixel noise).
        limb_k: a crack more than ``limb_k`` robust sigmas inside the cone is an occlusion edge (not
            the limb) and drops out.
        outside_px: residuals outside the cone stay quadratic up to this, pixels, then Huber (no
            occlusion puts a mask outside its fruit's silhouette; a segmenter's bleed does).
        bleed_px: cracks more than this outside the cone (pixels, and more than ``limb_k``
            robust sigmas) are set aside like occlusion edges: a touching fruit's pixels merged
            into the mask by a segmenter (a Huber tail still pulls the fit towards them by a
            pixel per crack). None: the Huber tail alone (masks that never bleed).
        min_views: fewest views with an outline (``min_view_px`` limb cracks or more).
        min_view_px: fewest limb cracks for a view to count.
        spheroid_min_views: fewest views for the spheroid; fewer: the sphere.
        diameter_range_m: (min, max) plausible fruit diameters, metres (default 30-140 mm); the
            size is bounded to it and a fit at a bound is no fruit (:class:`FitError`).
        aspect_prior: (mean, sigma) of the Gaussian prior on log(polar / equatorial semi-axis)
            (apples: height / width 0.75-1.15).
        axis_prior_deg: sigma (degrees) of the prior on the stem axis's angle from up (fruit hang
            about upright; it tells an oblate spheroid about the upright from a prolate one about
            a level axis, which side views alone hardly can); None: no prior.
        iterations: reweighting rounds at most.
        border_px: given boundary pixels within this of the image border are dropped (a mask's
            own border cut never gives cracks).
        point_loss_k: Huber threshold, in sigmas, of the dense points' residuals.
        sphere_bias, sphere_std: the sphere model's diameter is the outline sphere's times
            ``sphere_bias``, with a relative shape-model standard error ``sphere_std``: the mean
            and spread of (true maximum cross-section / outline-sphere diameter) on the synthetic
            apples A-D (:mod:`pomona.synth.shapes`; flattened B ~1.16, round A and lopsided D
            ~1.07, tall C ~0.99).
        spheroid_bias, spheroid_std: the same for the spheroid's equatorial diameter.
        view_clustered: widen the covariance to the sandwich estimate clustered by view where
            that is larger.
        misfit_ref_px: the limb misfit (:attr:`OutlineSphere.misfit_px`) of a good fit (pixel
            quantisation and shape); above it occlusion edges were taken for limb and the
            statistical part is multiplied by ``(misfit / misfit_ref_px) ** 2``.
        refit_misfit, refit_limb_k, refit_gain, refit_min_views: a spheroid fit whose limb
            misfit exceeds ``refit_misfit`` times ``misfit_ref_px`` took occlusion edges for limb
            (a fruit hidden in part in every view: the edges of the leaves across it agree with
            a smaller body nearer the camera well enough to hold the fit there). It is fitted
            again with ``limb_k`` = ``refit_limb_k``, which sets more of the outline aside, and
            the refit is kept when it states the size surely enough (its ``diameter_std`` under
            ``refit_gain`` times the first fit's: the misfit's inflation gone, against less
            coverage) and keeps an outline in ``refit_min_views`` views or more (fewer leave
            too little limb to tell a fruit from instances of several joined by mistake). On
            validation seed 4 with the true masks the six fits over 0.9 px erred by -45 to +39
            mm and their refits by -33 to +5; below it a stricter ``limb_k`` sets true limb
            aside and errs more. Validation seeds 1-4: true-mask recall 0.923 -> 0.966 at the
            same sizes (``benchmarks/DECISIONS.md``). Not for the sphere model (its misfit on a
            flattened or tall fruit is its shape's). ``refit_misfit`` None: no refit.
        coverage_ref, coverage_power: the shape-model terms grow as
            ``(coverage_ref / coverage) ** coverage_power`` below ``coverage_ref`` (a fruit seen
            in part says less about its shape).
        center_shape_std: the centre's shape-model standard error per axis, relative to the
            radius (the body's middle is not its spheroid's centre: tapered and lopsided fruit).
        mode_temperature: relative cost gap at which another spheroid mode's weight in
            ``mode_std`` falls by e.
        numeric_jacobian: the spheroid's outline Jacobian by forward differences (eight passes
            over the outline) instead of the analytic one (one pass, about 3x faster): a check,
            the fits agree within the solver's own tolerance.
        fit_views: a fruit seen in more views is fitted first on this many of them, spread by
            the direction they see it from (the sphere, the spheroid's starting axes and their
            ranking), and that fit then finished on all views (its reweighting rounds from
            there, the uncertainty on all): a long video's fruit seen in 40-60 keyframes costs
            about as much as one seen in this many. 20: on 120 keyframes at 1920x1080 with the
            true masks the fits took half the CPU of fits on all views, with the same sizes
            (median error 0.27 against 0.25 mm, RMSE without the worst two 0.56 against 0.57
            mm; ``benchmarks/DECISIONS.md``); videos of up to 20 keyframes are fitted on all.
            None: every stage on all views.
        edges: the free cracks of a view given with its colour (:attr:`OutlineObservation.
            color`) are moved onto the colour edge within ``edges.search_px`` of them
            (:func:`pomona.video.edges.snap_outline`) before the fit; None: the cracks as the
            mask gives them (so too for a view without colour).
    """

    model: str = "spheroid"
    start_scale_px: float = 1.0
    loss_scale_px: float = 0.5
    limb_k: float = 2.5
    outside_px: float = 3.0
    bleed_px: float | None = None
    min_views: int = 2
    min_view_px: int = 6
    spheroid_min_views: int = 3
    diameter_range_m: tuple[float, float] = (0.03, 0.14)
    aspect_prior: tuple[float, float] = (-0.07, 0.105)
    axis_prior_deg: float | None = 35.0
    iterations: int = 10
    border_px: float = 0.75
    point_loss_k: float = 3.0
    sphere_bias: float = 1.07
    sphere_std: float = 0.06
    spheroid_bias: float = 0.9956
    spheroid_std: float = 0.005
    view_clustered: bool = True
    misfit_ref_px: float = 0.45
    refit_misfit: float | None = 2.0
    refit_limb_k: float = 1.5
    refit_gain: float = 0.5
    refit_min_views: int = 4
    coverage_ref: float = 0.8
    coverage_power: float = 3.0
    center_shape_std: float = 0.006
    mode_temperature: float = 0.005
    numeric_jacobian: bool = False
    fit_views: int | None = 20
    edges: EdgeSnapConfig | None = field(default_factory=EdgeSnapConfig)

    def __post_init__(self) -> None:
        lo, hi = self.diameter_range_m
        if not 0 < lo < hi:
            raise InputError(f"OutlineConfig: diameter_range_m needs 0 < min < max, got {(lo, hi)}")
        if self.model not in _MODELS:
            raise InputError(f"OutlineConfig: model must be one of {_MODELS}, got {self.model!r}")
        if self.min_views < 2:
            raise InputError(f"OutlineConfig: min_views must be >= 2, got {self.min_views}")
        if not (self.start_scale_px > 0 and self.loss_scale_px > 0 and self.limb_k > 0):
            raise InputError("OutlineConfig: start_scale_px, loss_scale_px, limb_k must be > 0")
        if self.iterations < 1:
            raise InputError(f"OutlineConfig: iterations must be >= 1, got {self.iterations}")
        if self.fit_views is not None and self.fit_views < max(self.min_views, 3):
            raise InputError(f"OutlineConfig: fit_views must be None or >= 3, got {self.fit_views}")
        if self.bleed_px is not None and not self.bleed_px >= self.outside_px:
            raise InputError(
                f"OutlineConfig: bleed_px must be None or >= outside_px ({self.outside_px}), "
                f"got {self.bleed_px}"
            )
        if not self.aspect_prior[1] > 0:
            raise InputError("OutlineConfig: aspect_prior's sigma must be > 0")
        if self.refit_misfit is not None and not (
            self.refit_misfit > 0 and self.refit_limb_k > 0 and 0 < self.refit_gain <= 1
        ):
            raise InputError(
                "OutlineConfig: refit_misfit and refit_limb_k must be > 0, refit_gain in (0, 1]"
            )


@dataclass(frozen=True)
class OutlineObservation:
    """One calibrated view of one fruit.

    Attributes:
        cam_from_world: (3, 4) float64, ``x_cam = R @ x_world + t``, metres.
        intrinsics: the pinhole camera (undistorted image).
        mask: (H, W) bool, the fruit's visible pixels; or None when ``boundary_px`` is given.
        boundary_px: (N, 2) float64 outline pixels ``(u, v)`` (sub-pixel); None: from ``mask``.
        occluder: optional (H, W) bool, pixels known to lie in front of this fruit (nearer fruits'
            masks): the mask's cracks against them are no outline.
        origin: ``(y0, x0)`` pixels when ``mask`` and ``occluder`` are a window of the image
            (rows ``y0 ..``, columns ``x0 ..``; it must hold the mask's pixels and a pixel round
            them, or reach the image border): the same outline as the full-frame masks, without
            making them. None: ``mask`` is the whole image.
        color: optional (H, W, 3) uint8 RGB of the same window of the (undistorted) keyframe:
            with :attr:`OutlineConfig.edges` the mask's free cracks move onto its colour edge.
            Only the pixels within :attr:`~pomona.video.edges.EdgeSnapConfig.reach_px` of the
            mask are read.
    """

    cam_from_world: np.ndarray
    intrinsics: CameraIntrinsics
    mask: np.ndarray | None = None
    boundary_px: np.ndarray | None = None
    occluder: np.ndarray | None = None
    origin: tuple[int, int] | None = None
    color: np.ndarray | None = None


@dataclass(frozen=True)
class OutlineSphere:
    """A fruit's centre and size from its outlines.

    Attributes:
        center: (3,) float64, world frame, metres.
        radius: metres, half the estimated maximum cross-section diameter (:attr:`diameter`).
        covariance: (4, 4) float64 of ``(cx, cy, cz, radius)``, metres squared: the statistical
            part and the shape-model terms (see :class:`OutlineConfig`).
        center_std: (3,) float64, metres.
        radius_std: metres.
        n_views: views with an outline.
        n_boundary_px: limb cracks used, all views.
        rms_px: root mean square residual of the limb cracks, pixels.
        views_used: indices (into the observations) of the views with an outline.
        model: "spheroid" or "sphere": which model gave the size.
        sphere_radius: metres, the outline sphere's own radius (before any shape model).
        aspect: polar / equatorial semi-axis of the spheroid (1.0 for the sphere).
        axis: (3,) unit stem (symmetry) axis of the spheroid, world frame; None for the sphere.
        coverage: the share of the fruit's outlines that is limb (not occluded, not cut by the
            image border), mean over the views (0..1).
        misfit_px: robust sigma of the limb residuals about each view's own median, pixels
            (what a mask's offset all round, a one-pixel dilation, does not raise; a wrong limb
            classification does).
        mode_std: metres, the spread of the diameters of the spheroid's other modes that fit
            nearly as well (an oblate spheroid about the upright against a prolate one about a
            level axis), weighted by how nearly.
        n_points: dense points used (0 without).
    """

    center: np.ndarray
    radius: float
    covariance: np.ndarray
    center_std: np.ndarray
    radius_std: float
    n_views: int
    n_boundary_px: int
    rms_px: float
    views_used: tuple[int, ...]
    model: str = "sphere"
    sphere_radius: float = 0.0
    aspect: float = 1.0
    axis: np.ndarray | None = None
    coverage: float = 1.0
    misfit_px: float = 0.0
    mode_std: float = 0.0
    n_points: int = 0

    @property
    def diameter(self) -> float:
        """Estimated maximum cross-section diameter, metres."""
        return 2.0 * self.radius

    @property
    def diameter_std(self) -> float:
        """Standard error of :attr:`diameter`, metres (statistical and shape model)."""
        return 2.0 * self.radius_std


def mask_outline(mask: np.ndarray, occluder: np.ndarray | None = None) -> np.ndarray:
    """(N, 2) float64 ``(u, v)`` cracks of a binary mask: midpoints between a mask pixel and a
    4-neighbour outside it, both inside the image (none along the image border) and the outside
    one not in ``occluder`` ((H, W) bool, optional)."""
    m = np.asarray(mask, dtype=bool)
    rows = np.flatnonzero(m.any(axis=1))
    if rows.size == 0:
        return np.zeros((0, 2))
    cols = np.flatnonzero(m.any(axis=0))
    h, w = m.shape
    y0, y1 = max(rows[0] - 1, 0), min(rows[-1] + 2, h)
    x0, x1 = max(cols[0] - 1, 0), min(cols[-1] + 2, w)
    sub = m[y0:y1, x0:x1]
    occ = np.zeros_like(sub) if occluder is None else np.asarray(occluder, bool)[y0:y1, x0:x1]
    free = ~sub & ~occ
    ch = (sub[:, :-1] & free[:, 1:]) | (free[:, :-1] & sub[:, 1:])
    cv = (sub[:-1, :] & free[1:, :]) | (free[:-1, :] & sub[1:, :])
    vh, uh = np.nonzero(ch)
    vv, uv = np.nonzero(cv)
    u = np.concatenate([uh + 0.5, uv.astype(float)]) + x0
    v = np.concatenate([vh.astype(float), vv + 0.5]) + y0
    return np.stack([u, v], axis=1)


# --- inputs ------------------------------------------------------------------------------------
def _as_observation(obs, i: int) -> OutlineObservation:
    if isinstance(obs, OutlineObservation):
        return obs
    try:
        cfw, intr, data = obs
    except (TypeError, ValueError) as exc:
        raise InputError(
            f"observation {i}: give an OutlineObservation or (cam_from_world, intrinsics, "
            "mask or boundary pixels)"
        ) from exc
    data = np.asarray(data)
    if data.ndim == 2 and data.dtype == bool:
        return OutlineObservation(cfw, intr, mask=data)
    return OutlineObservation(cfw, intr, boundary_px=data)


def _pose(obs: OutlineObservation, i: int) -> tuple[np.ndarray, np.ndarray]:
    if not isinstance(obs.intrinsics, CameraIntrinsics):
        raise InputError(f"observation {i}: intrinsics must be a CameraIntrinsics")
    cfw = np.asarray(obs.cam_from_world, dtype=float)
    if cfw.shape != (3, 4) or not np.all(np.isfinite(cfw)):
        raise InputError(f"observation {i}: cam_from_world must be a finite (3, 4) matrix")
    R, t = cfw[:, :3], cfw[:, 3]
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
        raise InputError(f"observation {i}: cam_from_world's rotation is not a proper rotation")
    return R, t


def _outline_px(
    obs: OutlineObservation, i: int, border_px: float, edges: EdgeSnapConfig | None = None
) -> np.ndarray:
    intr = obs.intrinsics
    if obs.boundary_px is not None:
        px = np.asarray(obs.boundary_px, dtype=float).reshape(-1, 2)
        keep = (
            (px[:, 0] >= border_px - 0.5)
            & (px[:, 0] <= intr.width - 0.5 - border_px)
            & (px[:, 1] >= border_px - 0.5)
            & (px[:, 1] <= intr.height - 0.5 - border_px)
        )
        return px[keep & np.all(np.isfinite(px), axis=1)]
    if obs.mask is None:
        raise InputError(f"observation {i}: give a mask or boundary pixels")
    mask = np.asarray(obs.mask)
    shape = (intr.height, intr.width)
    if mask.dtype != bool or mask.ndim != 2:
        raise InputError(
            f"observation {i}: mask must be {shape} bool, got {mask.shape} {mask.dtype}"
        )
    if obs.origin is None:
        y0 = x0 = 0
        if mask.shape != shape:
            raise InputError(f"observation {i}: mask must be {shape} bool, got {mask.shape}")
    else:
        y0, x0 = (int(v) for v in obs.origin)
        if min(y0, x0) < 0 or y0 + mask.shape[0] > shape[0] or x0 + mask.shape[1] > shape[1]:
            raise InputError(
                f"observation {i}: a mask window of {mask.shape} at origin {(y0, x0)} reaches "
                f"past the {shape} image"
            )
    if not mask.any():
        raise InputError(f"observation {i}: the mask is empty; leave this view out")
    occ = obs.occluder
    if occ is not None and np.asarray(occ).shape != mask.shape:
        raise InputError(f"observation {i}: occluder must be {mask.shape} bool like the mask")
    px = mask_outline(mask, occ)
    if obs.color is not None and edges is not None:
        px = _snapped(px, mask, occ, obs.color, i, edges)
    if y0 or x0:
        px += (x0, y0)
    return px


def _snapped(px, mask, occ, color, i: int, edges: EdgeSnapConfig) -> np.ndarray:
    """The cracks ``px`` of ``mask`` (the window's pixels) moved onto ``color``'s edge."""
    col = np.asarray(color)
    if col.dtype != np.uint8 or col.shape != (*mask.shape, 3):
        raise InputError(
            f"observation {i}: color must be {(*mask.shape, 3)} uint8 RGB, the mask's window, "
            f"got {col.shape} {col.dtype}"
        )
    return snap_outline(px, mask, col, occ, edges)[0]


def _view_rays(obs: OutlineObservation, i: int, border_px: float, edges=None):
    """(N, 3) unit world rays of a view's outline, (N,) pixels per radian, eye (3,), R (3, 3)."""
    R, t = _pose(obs, i)
    px = _outline_px(obs, i, border_px, edges)
    intr = obs.intrinsics
    d = np.stack(
        [(px[:, 0] - intr.cx) / intr.fx, (px[:, 1] - intr.cy) / intr.fy, np.ones(len(px))], 1
    )
    n = np.linalg.norm(d, axis=1)
    # Pixels per radian across the ray: about f / cos(angle off the axis).
    scale = 0.5 * (intr.fx + intr.fy) * n
    return (d / n[:, None]) @ R, scale, -R.T @ t, R


def stacked_views(views: list, pts, psig) -> OutlineData:
    """The views' outline rays (each ``(rays (N, 3), pixels per radian (N,), eye (3,), R (3,
    3))``) with the fruit's points ``pts`` ((M, 3) metres or None) and their sigmas ``psig``
    as one :class:`~pomona.video.cones.OutlineData`."""
    return OutlineData(
        rays=np.concatenate([v[0] for v in views]),
        eyes=np.concatenate([np.broadcast_to(v[2], (len(v[0]), 3)) for v in views]),
        scale=np.concatenate([v[1] for v in views]),
        view_of=np.concatenate([np.full(len(v[0]), i) for i, v in enumerate(views)]),
        view_eyes=np.array([v[2] for v in views]),
        view_rot=np.array([v[3] for v in views]),
        points=pts,
        point_sigma=psig,
    )


def _check_points(points, point_sigma):
    if points is None:
        return None, None
    p = np.asarray(points, dtype=float)
    if p.ndim != 2 or p.shape[1] != 3 or not np.all(np.isfinite(p)):
        raise InputError(f"outline sphere: points must be finite (M, 3), got shape {p.shape}")
    if point_sigma is None:
        raise InputError("outline sphere: points need point_sigma (metres, one or one per point)")
    s = np.broadcast_to(np.asarray(point_sigma, dtype=float), (len(p),)).copy()
    if not np.all(np.isfinite(s) & (s > 0)):
        raise InputError("outline sphere: point_sigma must be positive and finite")
    if len(p) == 0:
        return None, None
    return p, s


# --- robust least squares ------------------------------------------------------------------------
def limb_weights(e: np.ndarray, scale: float, cfg: OutlineConfig) -> np.ndarray:
    """Weights of outline residuals ``e`` (pixels): 0 more than ``limb_k * scale`` inside (not
    the limb), Huber beyond ``max(limb_k * scale, outside_px)`` outside, 1 between; 0 beyond
    ``max(limb_k * scale, bleed_px)`` outside when ``bleed_px`` is set."""
    w = np.ones_like(e)
    w[e < -cfg.limb_k * scale] = 0.0
    t = max(cfg.limb_k * scale, cfg.outside_px)
    out = e > t
    w[out] = t / e[out]
    if cfg.bleed_px is not None:
        w[e > max(cfg.limb_k * scale, cfg.bleed_px)] = 0.0
    return w


def limb_sigma(e: np.ndarray, w: np.ndarray) -> float:
    """The robust sigma (pixels) of the outline residuals ``e`` the weights ``w`` keep as limb,
    about zero, at least the pixel grid's quantisation (the grid's alone when none is kept)."""
    limb = e[w > 0]
    if limb.size == 0:
        return _QUANT_PX
    return max(float(robust_sigma_about(limb, 0.0)), _QUANT_PX)


def _point_weights(model, x, data: OutlineData, cfg: OutlineConfig):
    if data.points is None:
        return None
    z = np.abs(model.points(x, data.points)[0]) / data.point_sigma
    return np.minimum(1.0, cfg.point_loss_k / np.maximum(z, 1e-12))


def _stacked(model, x, data: OutlineData, w, sigma: float, w_p, jac: bool = True):
    """The weighted residual vector (outline, points, prior) and its Jacobian."""
    e, J = model.outline(x, data, jac)
    sw = np.sqrt(w) / sigma
    fs, Js = [e * sw], [None if J is None else J * sw[:, None]]
    if data.points is not None:
        ep, Jp = model.points(x, data.points)
        swp = np.sqrt(w_p) / data.point_sigma
        fs.append(ep * swp)
        Js.append(Jp * swp[:, None])
    ep, Jp = model.prior(x)
    fs.append(ep)
    Js.append(Jp)
    return np.concatenate(fs), (np.concatenate(Js) if jac else None)


def levenberg_marquardt(fun_jac, x, lower, upper, x_scale, max_iter: int = 20) -> np.ndarray:
    """Minimise ``|f(x)|^2`` by damped Gauss-Newton steps kept within the bounds;
    ``fun_jac(x, jac)`` gives ``(f, J)`` (J None unless ``jac``): a trial step's Jacobian is
    only taken once the step is accepted and another step follows."""
    f, J = fun_jac(x, True)
    cost = float(f @ f)
    lam = 1e-3
    for it in range(max_iter):
        A, g = J.T @ J, J.T @ f
        D = np.diag(np.maximum(np.diag(A), 1e-12))
        while True:
            try:
                dx = np.linalg.solve(A + lam * D, -g)
            except np.linalg.LinAlgError:
                dx = np.zeros_like(x)
            xn = np.clip(x + dx, lower, upper)
            fn = fun_jac(xn, False)[0]
            cn = float(fn @ fn)
            if cn <= cost:
                break
            lam *= 4.0
            if lam > 1e8:
                return x
        small = np.abs((xn - x) / x_scale).max() < 1e-6 or cost - cn <= 1e-10 * cost
        x, f, cost = xn, fn, cn
        lam = max(lam / 3.0, 1e-9)
        if small or it == max_iter - 1:
            break
        J = fun_jac(x, True)[1]
    return x


def _irls(
    model,
    x0: np.ndarray,
    data: OutlineData,
    cfg: OutlineConfig,
    start_scale: float,
    rounds: int | None = None,
):
    """Iteratively reweighted least squares with the limb classification (at most ``rounds``,
    default ``cfg.iterations``); returns the solution, the crack weights and the outline
    residuals' robust sigma (pixels)."""
    x = np.clip(x0, model.lower + 1e-9, model.upper - 1e-9)
    w_prev = None
    for it in range(cfg.iterations if rounds is None else rounds):
        e = model.outline(x, data, jac=False)[0]
        scale = max(start_scale * 0.5**it, cfg.loss_scale_px)
        sigma = limb_sigma(e, limb_weights(e, scale, cfg))
        scale = max(scale, sigma)
        w = limb_weights(e, scale, cfg)
        w_p = _point_weights(model, x, data, cfg)
        xn = levenberg_marquardt(
            lambda p, jac, w=w, s=sigma, wp=w_p: _stacked(model, p, data, w, s, wp, jac),
            x,
            model.lower,
            model.upper,
            model.x_scale,
        )
        step = float(np.abs((xn - x) / model.x_scale).max())
        x = xn
        stable = w_prev is not None and np.array_equal(w > 0, w_prev > 0)
        w_prev = w
        if stable and step < 1e-3 and scale <= max(cfg.loss_scale_px, sigma) * 1.0001:
            break
    e = model.outline(x, data, jac=False)[0]
    w = limb_weights(e, max(cfg.loss_scale_px, limb_sigma(e, w_prev)), cfg)
    return x, w, limb_sigma(e, w)


def _robust_cost(model, x, data: OutlineData, sigma: float, cfg: OutlineConfig) -> float:
    """The robust cost at a common scale (to rank fits from different starts): quadratic on the
    limb, ``limb_k ** 2`` per crack set aside inside, Huber outside (constant beyond
    ``bleed_px``); plus the prior. Each view's
    residuals are taken about their limb median: a mask one pixel too large or too small all
    round (a segmenter's bias, which varies from view to view) then favours no shape."""
    z = model.outline(x, data, jac=False)[0] / sigma
    for i in range(data.n_views):
        k = data.view_of == i
        limb = z[k][np.abs(z[k]) <= cfg.limb_k]
        if limb.size:
            z[k] -= np.median(limb)
    k, t = cfg.limb_k, max(cfg.limb_k, cfg.outside_px / sigma)
    if cfg.bleed_px is not None:
        z = np.minimum(z, max(k, cfg.bleed_px / sigma))
    rho = np.where(z < -k, k * k, np.where(z > t, 2 * t * z - t * t, z * z))
    return float(rho.sum() + np.sum(model.prior(x)[0] ** 2))


def _covariance(model, x, data: OutlineData, w, sigma: float, cfg: OutlineConfig) -> np.ndarray:
    """Gauss-Newton covariance of ``x``, widened to the view-clustered sandwich where larger."""
    w_p = _point_weights(model, x, data, cfg)
    f, J = _stacked(model, x, data, w, sigma, w_p)
    H = J.T @ J
    try:
        cov0 = np.linalg.inv(H)
    except np.linalg.LinAlgError as exc:
        raise FitError("outline sphere: the views do not determine the fruit") from exc
    if not cfg.view_clustered:
        return cov0
    n_o = len(data.view_of)
    g = J[:n_o] * f[:n_o, None]
    k = data.n_views
    meat = np.zeros_like(H)
    for i in range(k):
        gi = g[data.view_of == i].sum(axis=0)
        meat += np.outer(gi, gi)
    meat *= k / max(k - min(len(x), k - 1), 1)
    gp = J[n_o:] * f[n_o:, None]
    meat += gp.T @ gp
    vals, vecs = np.linalg.eigh(cov0 @ meat @ cov0 - cov0)
    return cov0 + (vecs * np.clip(vals, 0.0, None)) @ vecs.T


# --- the fit ----------------------------------------------------------------------------------------
def fit_outline_sphere(
    observations: Sequence[OutlineObservation | tuple],
    config: OutlineConfig | None = None,
    points: np.ndarray | None = None,
    point_sigma: np.ndarray | float | None = None,
    up: np.ndarray | None = None,
) -> OutlineSphere:
    """Fit a fruit's centre and size to its outlines in several calibrated views (and dense points).

    Args:
        observations: one per view: an :class:`OutlineObservation`, or a tuple
            ``(cam_from_world (3, 4), intrinsics, mask (H, W) bool | boundary pixels (N, 2))``.
        config: settings; default :class:`OutlineConfig`.
        points: optional (M, 3) float64 surface points of this fruit, world frame, metres.
        point_sigma: (M,) or one float, metres: each point's standard error (needed with points).
        up: optional (3,) the world's up direction (the spheroid's axis prior); default the
            views' mean up (minus the cameras' y axes).

    Returns:
        :class:`OutlineSphere`.

    Raises:
        InputError: fewer than ``min_views`` observations, an empty mask, bad shapes or poses,
            points without sigmas.
        FitError: too few views with an outline, parallel rays, a fit behind a camera or outside
            the plausible sizes.
    """
    cfg = config or OutlineConfig()
    obs = [_as_observation(o, i) for i, o in enumerate(observations)]
    if len(obs) < cfg.min_views:
        raise InputError(
            f"outline sphere: {len(obs)} view(s) given, at least {cfg.min_views} needed "
            "(a fruit seen in one view has no 3D outline fit)"
        )
    views = [_view_rays(o, i, cfg.border_px, cfg.edges) for i, o in enumerate(obs)]
    keep = [i for i, v in enumerate(views) if len(v[0]) >= cfg.min_view_px]
    if len(keep) < cfg.min_views:
        raise FitError(
            f"outline sphere: only {len(keep)} view(s) have {cfg.min_view_px}+ outline pixels"
        )
    pts, psig = _check_points(points, point_sigma)
    data = stacked_views([views[i] for i in keep], pts, psig)
    fit = _fit_views(data, views, keep, pts, psig, cfg, up)
    limit = None if cfg.refit_misfit is None else cfg.refit_misfit * cfg.misfit_ref_px
    if fit.model != "spheroid" or limit is None or fit.misfit_px <= limit:
        return fit
    try:
        strict = _fit_views(data, views, keep, pts, psig, replace(cfg, limb_k=cfg.refit_limb_k), up)
    except FitError as exc:
        log.debug("refit with limb_k %.2f failed (%s)", cfg.refit_limb_k, exc)
        return fit
    if strict.n_views < cfg.refit_min_views:
        return fit
    return strict if strict.diameter_std < cfg.refit_gain * fit.diameter_std else fit


def _fit_views(data: OutlineData, views, keep, pts, psig, cfg: OutlineConfig, up) -> OutlineSphere:
    """The fit of :func:`fit_outline_sphere` under ``cfg``: first on ``cfg.fit_views`` views
    spread by direction and finished on all, or (failing that, or with few views) on all."""
    spread = _spread_views(data, cfg.fit_views)
    if spread is not None:
        try:
            sub = stacked_views([views[keep[i]] for i in spread], pts, psig)
            best, r_sphere = _fit_modes(sub, cfg, up)
            model, x, _, sigma, mode_std = best
            x, w, sigma = _irls(model, x, data, cfg, max(sigma, cfg.loss_scale_px))
            _check_fit(model, x, w, data, cfg)
            return _result((model, x, w, sigma, mode_std), data, keep, cfg, r_sphere)
        except FitError as exc:
            log.debug("fit on %d spread views failed (%s); fitting all views", len(spread), exc)
    best, r_sphere = _fit_modes(data, cfg, up)
    return _result(best, data, keep, cfg, sphere_radius=r_sphere)


def _fit_modes(data: OutlineData, cfg: OutlineConfig, up: np.ndarray | None):
    """The outline sphere and (for the spheroid model) the best spheroid mode: the fit
    ``(model, x, weights, sigma, mode_std)`` and the outline sphere's radius."""
    best = (*_best_sphere(data, cfg), 0.0)
    x = best[1]
    used = _check_fit(*best[:3], data, cfg)
    if cfg.model == "spheroid" and len(used) >= cfg.spheroid_min_views:
        best = _best_spheroid(best, data, cfg, up)
    return best, float(x[3])


def _spread_views(data: OutlineData, n: int | None) -> list[int] | None:
    """``n`` of the views spread by the direction they see the fruit from (farthest-point
    sampling of their mean outline rays, from the view with the most outline pixels), in
    view order; None when there are no more than ``n``."""
    if n is None or data.n_views <= n:
        return None
    counts = np.bincount(data.view_of, minlength=data.n_views)
    dirs = np.zeros((data.n_views, 3))
    np.add.at(dirs, data.view_of, data.rays)
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    chosen = [int(np.argmax(counts))]
    near = dirs @ dirs[chosen[0]]
    for _ in range(n - 1):
        k = int(np.argmin(near))
        chosen.append(k)
        near = np.maximum(near, dirs @ dirs[k])
    return sorted(set(chosen))


def _best_sphere(data: OutlineData, cfg: OutlineConfig):
    """The outline sphere from the views' enclosing cones: (model, x, weights, sigma)."""
    sphere = SphereModel(cfg.diameter_range_m, cfg.sphere_bias, cfg.sphere_std)
    return (sphere, *_irls(sphere, initial_sphere(data), data, cfg, cfg.start_scale_px))


def _start_axes(data: OutlineData, up: np.ndarray | None) -> list[np.ndarray]:
    """Up (given, or the views' mean: a handheld camera's up is about the world's), and the views'
    mean right and viewing directions across it."""
    if up is None:
        up = -data.view_rot[:, 1, :].mean(axis=0)
    up = np.asarray(up, dtype=float) / np.linalg.norm(up)
    fwd = data.view_rot[:, 2, :].mean(axis=0)
    fwd -= (fwd @ up) * up
    fwd /= np.linalg.norm(fwd)
    return [up, np.cross(up, fwd), fwd]


def _best_spheroid(sphere_fit, data: OutlineData, cfg: OutlineConfig, up: np.ndarray | None):
    """The spheroid from three starting axes: two rounds from each, ranked by robust cost at the
    smallest of their sigmas (a wrong mode fits the limb worse), the best one finished; or the
    sphere when none fits."""
    _, xs, _, sigma_s, _ = sphere_fit
    start = max(sigma_s, cfg.loss_scale_px)
    axes = _start_axes(data, up)
    trials = []
    for axis in axes:
        model = SpheroidModel(
            cfg.diameter_range_m,
            cfg.spheroid_bias,
            cfg.spheroid_std,
            cfg.aspect_prior,
            axis,
            axes[0],
            cfg.axis_prior_deg,
            cfg.numeric_jacobian,
        )
        x0 = np.concatenate([xs[:3], [math.log(xs[3]), model.prior_mean, 0.0, 0.0]])
        trials.append((model, *_irls(model, x0, data, cfg, start, rounds=2)))
    common = min(t[3] for t in trials)
    costs = np.array([_robust_cost(m, x, data, common, cfg) for m, x, _, _ in trials])
    sizes = np.array([m.size(x)[0] for m, x, _, _ in trials])
    for k in np.argsort(costs):
        model, x = trials[k][:2]
        x, w, sigma = _irls(model, x, data, cfg, max(trials[k][3], cfg.loss_scale_px))
        try:
            _check_fit(model, x, w, data, cfg)
        except FitError as exc:
            log.debug("spheroid from axis %s set aside: %s", model.basis[0], exc)
            continue
        # The modes that fit nearly as well: weights exp(-relative cost gap / temperature).
        wts = np.exp(-(costs - costs[k]) / (cfg.mode_temperature * costs[k]))
        wts[k] = 1.0
        spread = float(np.sqrt(np.sum(wts * (sizes - sizes[k]) ** 2) / np.sum(wts)))
        return model, x, w, sigma, 2.0 * spread
    return sphere_fit


def _check_fit(model, x, w, data: OutlineData, cfg: OutlineConfig) -> list[int]:
    """Raise :class:`FitError` for a fit at a size bound, behind or around a camera, or left with
    too few views; return the views with an outline."""
    at_bound = (x[3] <= model.lower[3] + 1e-6) or (x[3] >= model.upper[3] - 1e-6)
    if at_bound:
        raise FitError(
            f"outline sphere: the fit reached the size bound (allowed diameters "
            f"{1e3 * cfg.diameter_range_m[0]:.0f}-{1e3 * cfg.diameter_range_m[1]:.0f} mm): "
            "the outlines are no single fruit"
        )
    r, _, _ = model.describe(x)
    depth = np.einsum("vij,vj->vi", data.view_rot, x[:3] - data.view_eyes)[:, 2]
    if np.any(depth <= 1.05 * r):
        raise FitError("outline sphere: the fit lies behind or around a camera")
    counts = np.bincount(data.view_of[w > 0], minlength=data.n_views)
    used = [i for i in range(data.n_views) if counts[i] >= cfg.min_view_px]
    if len(used) < cfg.min_views:
        raise FitError(
            f"outline sphere: only {len(used)} view(s) keep {cfg.min_view_px}+ limb pixels "
            "after the occlusion edges are set aside"
        )
    return used


def _within_view_rms(e: np.ndarray, view_of: np.ndarray) -> float:
    """Robust sigma (pixels) of residuals ``e`` about their view's median."""
    if e.size == 0:
        return 0.0
    dev = np.empty_like(e)
    for i in np.unique(view_of):
        k = view_of == i
        dev[k] = e[k] - np.median(e[k])
    return float(robust_sigma_about(dev, 0.0))


def limb_coverage(counts: np.ndarray, c: np.ndarray, r: float, data: OutlineData) -> float:
    """Mean over views of limb cracks over those of a whole digitised outline (a circle of
    radius ``rho`` pixels has about ``8 rho`` cracks)."""
    D = np.linalg.norm(c - data.view_eyes, axis=1)
    f = np.array([np.median(data.scale[data.view_of == i]) for i in range(data.n_views)])
    rho = f * np.arcsin(np.clip(r / D, 0.0, 1.0))
    return float(np.mean(np.clip(counts / np.maximum(8.0 * rho, 1.0), 0.0, 1.0)))


def _stated_covariance(model, x, fit_cov, radius, coverage, misfit, mode_std, cfg):
    """(4, 4) covariance of (centre, radius) as stated: the statistical part (inflated where the
    limb misfit says occlusion edges were taken for limb) and the shape-model terms."""
    _, g = model.size(x)
    T = np.zeros((4, len(x)))
    T[:3, :3] = np.eye(3)
    T[3] = g
    inflate = max(1.0, (misfit / cfg.misfit_ref_px) ** 2)
    cov = (T @ fit_cov @ T.T) * inflate**2
    occl = max(1.0, (cfg.coverage_ref / max(coverage, 1e-3)) ** cfg.coverage_power)
    shape = radius * model.shape_std * occl
    cov[3, 3] += shape**2 + (0.5 * mode_std) ** 2
    cov[:3, :3] += np.eye(3) * (radius * cfg.center_shape_std * occl) ** 2
    return cov


def _result(
    fit, data: OutlineData, keep: list[int], cfg: OutlineConfig, sphere_radius: float
) -> OutlineSphere:
    model, x, w, sigma, mode_std = fit
    radius = model.size(x)[0]
    e = model.outline(x, data, jac=False)[0]
    limb = w > 0
    counts = np.bincount(data.view_of[limb], minlength=data.n_views)
    used = tuple(keep[i] for i in range(data.n_views) if counts[i] >= cfg.min_view_px)
    coverage = limb_coverage(counts, x[:3], sphere_radius, data)
    misfit = _within_view_rms(e[limb], data.view_of[limb])
    fit_cov = _covariance(model, x, data, w, sigma, cfg)
    cov = _stated_covariance(model, x, fit_cov, radius, coverage, misfit, mode_std, cfg)
    _, aspect, axis = model.describe(x)
    return OutlineSphere(
        center=np.array(x[:3], dtype=float),
        radius=float(radius),
        covariance=cov,
        center_std=np.sqrt(np.diag(cov)[:3]),
        radius_std=float(math.sqrt(cov[3, 3])),
        n_views=len(used),
        n_boundary_px=int(limb.sum()),
        rms_px=float(np.sqrt(np.mean(e[limb] ** 2))),
        views_used=used,
        model=model.name,
        sphere_radius=sphere_radius,
        aspect=float(aspect),
        axis=None if axis is None else np.array(axis, dtype=float),
        coverage=coverage,
        misfit_px=misfit,
        mode_std=mode_std,
        n_points=0 if data.points is None else len(data.points),
    )
