"""The cone of rays tangent to one fruit, from the free edges of its mask.

The fit is done in the *centre view*: contour pixels become unit rays, rotated so that the cone's
axis is the z axis, then projected onto the plane ``z = 1``. There a sphere's cone is an exact circle
of radius ``tan(alpha)`` (``sin(alpha) = R / D``), wherever the fruit sits in the image, so no
off-axis stretch biases the size. An ellipse is fitted too, for fruits that are not round in view.
The free edges come from :mod:`pomona.rgbd.edges`, the circle and ellipse fits from
:mod:`pomona.rgbd.conic`.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from pomona._jit import njit
from pomona.camera import CameraIntrinsics
from pomona.errors import FitError, InputError
from pomona.geometry import rotation_to_z_unit
from pomona.rgbd.conic import circle_rms, fit_circle, fit_fruit_ellipse, limb_points
from pomona.rgbd.edge_search import search_edges
from pomona.rgbd.edges import CONTOUR_BIAS_PX, free_edges_with_normals, snap_to_edges
from pomona.rgbd.rim import rim_points
from pomona.stats import robust_sigma_about

__all__ = [
    "APPLE_ASPECT_PRIOR",
    "UP_CAM",
    "SilhouetteConfig",
    "SilhouetteFit",
    "center_doubt",
    "fit_silhouette",
    "sphere_from_cone",
]

# A level camera (OpenCV frame: y down) sees hanging fruit with the stem up.
UP_CAM = np.array([0.0, -1.0, 0.0])


# log(height / width) of apple outlines: height/width 0.75-1.1 (mean 0.93).
APPLE_ASPECT_PRIOR = (-0.07, 0.1)


@dataclass(frozen=True)
class SilhouetteConfig:
    """Options of the outline fit (:func:`fit_silhouette`).

    Attributes:
        min_free_fraction, min_free_px: the free share of the contour and the free pixels
            needed to fit; with a centre prior only ``min_free_px``, which is then enough for
            the ellipse too (else ``ellipse_min_px``).
        ellipse_min_free_fraction: with ``stem_up=None``, the free share of the edge a free
            ellipse needs.
        ellipse_min_px: free pixels the ellipse needs without a centre prior.
        inner_trim_px: free-edge pixels farther than this (or 2.5 robust sigmas) inside the
            fitted circle are taken as misclassified occluded edges and left out; for the
            ellipse, also those as far outside it (a neighbour the mask ran onto).
        stem_up: (3,) camera-frame direction the fruits' stem axes lean towards (default:
            image up, a level camera and hanging fruit), or None for no prior on the
            orientation.
        aspect_prior: (mean, sigma) of ``log(height / width)`` of the fruit's outline
            (:data:`APPLE_ASPECT_PRIOR`).
        tilt_sigma: radians, prior spread of the outline's stem direction about ``stem_up``.
        center_prior_soft: the centre prior's soft-L1 scale, in its sigmas: a prior farther
            than this from where the outline's own points put the centre pulls with a
            near-constant force, so that a wrong prior (a sphere fitted to noisy stereo depth)
            does not drag a good outline along (1-3 tried on the benchmark and the validation set,
            colour and true masks: 1-1.5 best).
        edge_noise_px: outline pixel noise assumed by the ellipse fit, pixels.
        probe_px: an edge pixel is occluded where a probe this many pixels outward finds
            something in front of the fruit's limb (:func:`free_edges`).
        snap_inside_px, snap_outside_px, snap_min_contrast, snap_min_shift_px: the colour-edge
            snap of the free edge points (:func:`snap_to_edges`'s ``inside_px``,
            ``outside_px``, ``min_contrast``, ``min_shift_px``).
        snap_search_px: where > 0, the snap searches the colour edge within this many pixels
            of the outline on either side instead (a field segmenter's mask edge runs over the
            limb as often as short of it; :func:`pomona.rgbd.edge_search.search_edges`, with
            ``snap_min_contrast``); 0: the outward snap above.
        snap_margin_px: that search's colour references lie this far beyond its window.
        rim_tol_px: where > 0 and at least ``rim_min_free_fraction`` of the outline is free,
            the fits keep only the outline points within twice this many pixels of the ellipse
            most of them lie within this of (:func:`pomona.rgbd.rim.rim_points`): a leaf bit
            the mask took in bulges out of the rim, a missed shaded side cuts a chord inside
            it; 0: no such consensus.
        rim_min_free_fraction: the free share of the outline that consensus needs.
    """

    min_free_fraction: float = 0.25
    min_free_px: int = 12
    ellipse_min_free_fraction: float = 0.6
    ellipse_min_px: int = 20
    inner_trim_px: float = 1.5
    stem_up: tuple[float, float, float] | None = (0.0, -1.0, 0.0)
    aspect_prior: tuple[float, float] = APPLE_ASPECT_PRIOR
    tilt_sigma: float = 0.35
    center_prior_soft: float = 1.5
    edge_noise_px: float = 0.5
    probe_px: tuple[int, ...] = (2, 3, 4)
    snap_inside_px: float = 1.0
    snap_outside_px: float = 3.0
    snap_min_contrast: float = 12.0
    snap_min_shift_px: float = 0.5
    snap_search_px: float = 0.0
    snap_margin_px: float = 1.0
    rim_tol_px: float = 0.0
    rim_min_free_fraction: float = 0.5

    def __post_init__(self) -> None:
        # Tuples, so that the options compare, hash and go to JSON (an array may be given).
        if self.stem_up is not None:
            object.__setattr__(self, "stem_up", tuple(float(v) for v in self.stem_up))
        object.__setattr__(self, "aspect_prior", tuple(float(v) for v in self.aspect_prior))
        object.__setattr__(self, "probe_px", tuple(int(v) for v in self.probe_px))
        if not (self.snap_search_px >= 0 and self.snap_margin_px >= 0 and self.rim_tol_px >= 0):
            raise InputError(
                "silhouette: snap_search_px, snap_margin_px and rim_tol_px must be >= 0, got "
                f"{self.snap_search_px}, {self.snap_margin_px}, {self.rim_tol_px}"
            )
        if not 0 <= self.rim_min_free_fraction <= 1:
            raise InputError(
                f"silhouette: rim_min_free_fraction must be in [0, 1], got "
                f"{self.rim_min_free_fraction}"
            )


_DEFAULT = SilhouetteConfig()


@dataclass(frozen=True)
class SilhouetteFit:
    """The cone of rays tangent to one fruit, from the free edges of its mask.

    Attributes:
        axis: (3,) unit ray (camera frame) through the silhouette's centre.
        tan_radius: tangent of the cone's half-angle from the circle fit (a sphere of radius R at
            distance D from the camera has ``sin(alpha) = R / D``).
        tan_axes: (2,) tangents of the outline's half-width across the stem axis (the maximum
            cross-section) and half-height along it, from the ellipse fit (equal to
            ``tan_radius`` twice where too little edge is free for an ellipse).
        center_px: (2,) pixel (u, v) of the axis.
        free_fraction: share of the contour that is the fruit's own limb.
        n_free: number of free contour pixels used.
        rmse_px: RMS residual of the circle fit, pixels.
        tan_radius_std: standard error of ``tan_radius`` from the circle fit's covariance (large
            for a short arc).
        tan_center_std: standard error of the axis' direction (tangent units, the larger of its
            two coordinates in the centre view), likewise.
        mask_area_px: pixels in the mask.
        full_area_px: pixels the whole silhouette would cover (from the fit).
        centred: whether the ellipse was fitted under a ``center_prior`` (its centre then holds
            that prior's information too).
        center_doubt: with a ``center_prior``, how much the cone's radius (tangent units) hangs
            on which of the two witnesses of its centre is right: the median distance of the
            fitted outline points from the prior's centre less that from the outline's own
            (``axis``; :func:`center_doubt`); 0 without a prior. A short arc's radius moves with its
            centre one to one, a closed outline's hardly at all.
    """

    axis: np.ndarray
    tan_radius: float
    tan_axes: np.ndarray
    center_px: np.ndarray
    free_fraction: float
    n_free: int
    rmse_px: float
    tan_radius_std: float
    tan_center_std: float
    mask_area_px: int
    full_area_px: float
    centred: bool = False
    center_doubt: float = 0.0

    @property
    def visible_fraction(self) -> float:
        """Mask area over the area of the whole silhouette, in [0, 1]."""
        return float(min(1.0, self.mask_area_px / max(self.full_area_px, 1.0)))


def fit_silhouette(
    mask: np.ndarray,
    intrinsics: CameraIntrinsics,
    depth_m: np.ndarray | None = None,
    *,
    occupied: np.ndarray | None = None,
    color: np.ndarray | None = None,
    center_prior: tuple[np.ndarray, float] | None = None,
    config: SilhouetteConfig | None = None,
    **options,
) -> SilhouetteFit:
    """Fit the cone tangent to one fruit from the free edges of its mask.

    Args:
        mask: (H, W) bool region of one fruit.
        intrinsics: the colour camera's (the mask's pixels).
        depth_m: (H, W) registered depth in metres, to tell occluded edges from free ones.
        occupied: (H, W) bool, pixels of other fruits.
        color: (H, W, 3) uint8 RGB of the same image: free edge points are moved onto its
            colour edge (:func:`snap_to_edges`), correcting masks that stop short of the limb.
        center_prior: ``(direction (3,) unit vector, sigma)``: a prior on the ellipse's
            centre, the ray through the fruit's centre (from its depth points), with standard
            error ``sigma`` in tangent units (metres across per metre of distance); Gaussian
            near it, soft-L1 beyond ``config.center_prior_soft`` sigmas. An outline hidden on
            one side fixes its width only together with its centre; the prior separates the
            two, and a short free arc then still gives the width.
        config: the fit's options (:class:`SilhouetteConfig`); ``options`` override its fields
            (``stem_up=None``, ``min_free_fraction=0.5``, ...).

    The outline is also fitted with an ellipse whose minor axis is the stem direction (a fruit
    seen from the side is a spheroid's outline, its width across the stem the maximum
    cross-section), under the priors so that a partly occluded outline still fixes it; with
    ``stem_up=None`` a free ellipse is fitted where at least ``ellipse_min_free_fraction`` of the
    edge is free.

    Raises:
        InputError: mask of the wrong shape, a bad centre prior.
        FitError: too little free edge to fit (a heavily occluded fruit).
    """
    cfg = dataclasses.replace(config or _DEFAULT, **options) if options else config or _DEFAULT
    mask = np.asarray(mask, dtype=bool)
    _check_images(mask, intrinsics, depth_m, color)
    center_prior = _checked_prior(center_prior)
    f_px = 0.5 * (intrinsics.fx + intrinsics.fy)
    pts, bias, frac = _free_points(mask, depth_m, occupied, color, f_px, center_prior, cfg)
    k = intrinsics
    rays, axis, mask_area = _rays_and_axis(pts, np.ascontiguousarray(mask), k.fx, k.fy, k.cx, k.cy)
    axis, rot, xy, use, c, r, r_std, c_std = _cone_iterations(
        rays, axis, f_px, cfg.min_free_px, cfg.inner_trim_px
    )
    use, (c, r, r_std, c_std) = _rim(xy, use, (c, r, r_std, c_std), f_px, frac, cfg)
    # Remove the half-pixel inward bias of contour pixels (in tangent units: pixels / f).
    tan_r = r + bias
    tan_axes, axis, centred = _outline_axes(
        xy, use, (c, r, tan_r, bias), rot, axis, f_px, frac, center_prior, cfg
    )
    doubt = _prior_doubt(xy[use], rot, axis, center_prior)
    center_px = np.array(intrinsics.project_point(axis))
    # Area of the whole silhouette in pixels (cone cross-section at z=1, scaled by f^2; the
    # off-axis stretch of the image over the centre view is ~1/cos^3 of the axis angle).
    stretch = 1.0 / axis[2] ** 3
    full_area = math.pi * tan_axes[0] * tan_axes[1] * intrinsics.fx * intrinsics.fy * stretch
    return SilhouetteFit(
        axis=axis,
        tan_radius=float(tan_r),
        tan_axes=tan_axes,
        center_px=center_px,
        free_fraction=float(frac),
        n_free=np.count_nonzero(use),
        rmse_px=circle_rms(xy[use], c[0], c[1], r) * f_px,
        tan_radius_std=float(r_std),
        tan_center_std=float(c_std),
        mask_area_px=mask_area,
        full_area_px=float(full_area),
        centred=centred,
        center_doubt=doubt,
    )


def center_doubt(xy: np.ndarray, center: np.ndarray, prior_ray: np.ndarray) -> float:
    """The change in a cone's radius (tangent units) between two witnesses of its centre: the
    median distance of the outline points ``xy`` (M, 2, centre view) from the centre that the
    (3,) ray ``prior_ray`` (centre-view frame, in front of the camera) gives, less their median
    distance from ``center`` (2,), the outline's own centre. Signed: positive where the
    prior's centre would make the fruit larger."""
    c0 = np.asarray(prior_ray, float)[:2] / float(prior_ray[2])
    pts = np.asarray(xy, float)
    own = float(np.median(np.hypot(pts[:, 0] - center[0], pts[:, 1] - center[1])))
    other = float(np.median(np.hypot(pts[:, 0] - c0[0], pts[:, 1] - c0[1])))
    return other - own


def _prior_doubt(xy: np.ndarray, rot: np.ndarray, axis: np.ndarray, center_prior) -> float:
    """:func:`center_doubt` of the fitted outline points ``xy`` (M, 2, the centre view of
    ``rot`` (3, 3)) between the outline's centre as fitted (``axis`` (3,): its ellipse's, or its
    circle's) and the centre prior's ray; 0 without a prior."""
    if center_prior is None:
        return 0.0
    own = rot @ axis
    return center_doubt(xy, own[:2] / own[2], rot @ center_prior[0])


def _rim(xy, use, circle, f_px: float, frac: float, cfg: SilhouetteConfig):
    """``(use, circle)``: with ``cfg.rim_tol_px`` and at least ``cfg.rim_min_free_fraction`` of
    the outline free, the centre-view points ``xy`` (M, 2) on the fruit's rim
    (:func:`pomona.rgbd.rim.rim_points`: a leaf bit's bulge and a missed side's chord left out)
    and the circle ``(centre (2,), r, r_std, c_std)`` refitted to them; else as given."""
    if cfg.rim_tol_px <= 0 or frac < cfg.rim_min_free_fraction:
        return use, circle
    rim = rim_points(xy * f_px, circle[1] * f_px, tol=cfg.rim_tol_px)
    if rim is None or np.count_nonzero(rim) < cfg.min_free_px or np.array_equal(rim, use):
        return use, circle
    sel = xy[rim]
    cx, cy, r, r_std, c_std = fit_circle(sel[:, 0].copy(), sel[:, 1].copy())
    return rim, (np.array([cx, cy]), r, r_std, c_std)


def _free_points(mask, depth_m, occupied, color, f_px: float, center_prior, cfg: SilhouetteConfig):
    """``(points (M, 2) pixel (u, v), bias, free share)``: the free edge points of the mask,
    moved onto the colour edge where ``color`` is given, the inward bias of contour pixels that
    is left (tangent units) and the free share of the contour. Raises :class:`FitError` where too
    little is free."""
    cnt, free, normal = free_edges_with_normals(
        mask, depth_m, f_px=f_px, occupied=occupied, probe_px=cfg.probe_px
    )
    n_free = np.count_nonzero(free)
    frac = n_free / max(len(cnt), 1)
    # With the centre known, a short free arc still gives the radius.
    least_fraction = 0.0 if center_prior is not None else cfg.min_free_fraction
    if n_free < cfg.min_free_px or frac < least_fraction:
        raise FitError(
            f"silhouette: only {n_free} of {len(cnt)} edge pixels are free ({frac:.0%}); "
            "the fruit is too occluded for its outline to size it"
        )
    pts = cnt[free].astype(float)
    if color is None:
        return pts, CONTOUR_BIAS_PX / f_px, frac
    # Put each free edge point on the colour edge (offsets include the half pixel from a pixel
    # centre to the outline, so no global bias is added).
    nrm = normal[free]
    return pts + _snap(pts, nrm, color, cfg)[:, None] * nrm, 0.0, frac


def _check_images(mask, intrinsics: CameraIntrinsics, depth_m, color) -> None:
    """Raise :class:`InputError` where the mask does not fit the camera or the depth or colour
    image is of another size than the mask."""
    intrinsics.check_image(mask.shape, "mask")
    if depth_m is not None and np.shape(depth_m) != mask.shape:
        raise InputError(f"silhouette: depth {np.shape(depth_m)} and mask {mask.shape} differ")
    if color is not None and np.shape(color)[:2] != mask.shape:
        raise InputError(f"silhouette: colour {np.shape(color)} and mask {mask.shape} differ")


def _checked_prior(center_prior) -> tuple[np.ndarray, float] | None:
    """The centre prior ``(direction (3,), sigma)`` with a unit direction, or None; raises
    :class:`InputError` for a direction not in front of the camera or a sigma not > 0."""
    if center_prior is None:
        return None
    direction, sigma = np.asarray(center_prior[0], float), float(center_prior[1])
    if direction.shape != (3,) or not np.isfinite(direction).all() or direction[2] <= 0:
        raise InputError(
            f"silhouette: the centre prior's direction must be a 3-vector in front of the "
            f"camera, got {center_prior[0]!r}"
        )
    if not sigma > 0:
        raise InputError(f"silhouette: the centre prior's sigma must be > 0, got {sigma!r}")
    return direction / np.linalg.norm(direction), sigma


def _snap(pts: np.ndarray, normals: np.ndarray, color: np.ndarray, cfg: SilhouetteConfig):
    """:func:`snap_to_edges` (or, with ``snap_search_px``, :func:`search_edges`) with the
    config's snap options: (M,) offsets, pixels; where no edge is found, the offset from a pixel
    centre to the mask's outline (:data:`CONTOUR_BIAS_PX`)."""
    if cfg.snap_search_px > 0:
        off = search_edges(
            pts,
            normals,
            color,
            search_px=cfg.snap_search_px,
            margin_px=cfg.snap_margin_px,
            min_contrast=cfg.snap_min_contrast,
        )
        return np.where(np.isnan(off), CONTOUR_BIAS_PX, off)
    return snap_to_edges(
        pts,
        normals,
        color,
        inside_px=cfg.snap_inside_px,
        outside_px=cfg.snap_outside_px,
        min_contrast=cfg.snap_min_contrast,
        min_shift_px=cfg.snap_min_shift_px,
    )


def _outline_axes(xy, use, circle, rot, axis, f_px, frac, center_prior, cfg: SilhouetteConfig):
    """``(tan_axes (2,), axis (3,), centred)`` of :class:`SilhouetteFit`: the ellipse's
    half-axes and centre where one can be fitted and is plausible, else the circle's (``circle``
    = (centre (2,), radius, bias-corrected radius, bias), tangent units, in the last centre
    view ``rot``; ``xy`` (M, 2) the free edge points there, ``use`` (M,) bool those the circle
    kept)."""
    c, r, tan_r, bias = circle
    tan_axes = np.array([tan_r, tan_r])
    ellipse_min_px = cfg.ellipse_min_px if center_prior is None else cfg.min_free_px
    if np.count_nonzero(use) < ellipse_min_px or (
        cfg.stem_up is None and frac < cfg.ellipse_min_free_fraction
    ):
        return tan_axes, axis, False
    # The ellipse trims its own inner points: a flattened fruit's flanks lie inside the
    # circle through its sides without being misread edges.
    ell = fit_fruit_ellipse(
        xy,
        c,
        r,
        rot,
        f_px,
        stem_up=cfg.stem_up,
        aspect_prior=cfg.aspect_prior,
        tilt_sigma=cfg.tilt_sigma,
        inner_trim_px=cfg.inner_trim_px,
        start=use,
        center_prior=center_prior,
        edge_noise_px=cfg.edge_noise_px,
        center_prior_soft=cfg.center_prior_soft,
    )
    if ell is None:
        return tan_axes, axis, False
    ec, a, b = ell
    a, b = a + bias, b + bias
    # Without a centre prior the ellipse must roughly agree with the circle (a short arc leaves
    # it loose); with one it is the better fit of the two.
    if center_prior is None and not (0.5 * tan_r < min(a, b) and max(a, b) < 2.0 * tan_r):
        return tan_axes, axis, False
    # The ellipse's centre is the fruit's: the circle through a flattened fruit's limb points
    # sits off it towards the arcs it keeps.
    new = rot.T @ np.array([ec[0], ec[1], 1.0])
    return np.array([a, b]), new / np.linalg.norm(new), center_prior is not None


@njit
def _rays_and_axis(pts, mask, fx, fy, cx, cy):
    """The unit rays (M, 3) of outline pixels ``pts`` (M, 2) (u, v), the unit ray through the
    centroid of ``mask`` (H, W) bool, and the mask's pixel count."""
    m = pts.shape[0]
    rays = np.empty((m, 3))
    for i in range(m):
        x, y = (pts[i, 0] - cx) / fx, (pts[i, 1] - cy) / fy
        n = math.sqrt(x * x + y * y + 1.0)
        rays[i, 0], rays[i, 1], rays[i, 2] = x / n, y / n, 1.0 / n
    su = sv = 0.0
    count = 0
    for v in range(mask.shape[0]):
        for u in range(mask.shape[1]):
            if mask[v, u]:
                su += u
                sv += v
                count += 1
    axis = np.array([(su / max(count, 1) - cx) / fx, (sv / max(count, 1) - cy) / fy, 1.0])
    return rays, axis / math.sqrt(axis[0] ** 2 + axis[1] ** 2 + 1.0), count


@njit
def _cone_iterations(rays, axis, f_px, min_free_px, inner_trim_px):
    """The circle fits of :func:`fit_silhouette`: the cone through the free edges' unit rays
    (M, 3), refitted about its own axis up to six times (from the mask's mean ray ``axis``).
    From the second round on the fit keeps the points of the circle most of the outline agrees
    with (:func:`limb_points`), and from the third it drops the points well inside the circle
    (edges taken for free that are not: a leaf on the fruit's front, mask slop) until they no
    longer change. Returns ``(axis (3,), the last centre view's rotation (3, 3), the rays in it
    (M, 2) tangent units, the points used (M,) bool, centre (2,), radius, radius std, centre
    std)``."""
    m = rays.shape[0]
    use = np.ones(m, np.bool_)
    xy = np.empty((m, 2))
    rot = np.eye(3)
    c = np.zeros(2)
    r = r_std = c_std = 0.0
    for it in range(6):
        rot = rotation_to_z_unit(axis)
        for i in range(m):  # the rays in the centre view: rot @ ray, divided by its z
            q = np.empty(3)
            for j in range(3):
                q[j] = rot[j, 0] * rays[i, 0] + rot[j, 1] * rays[i, 1] + rot[j, 2] * rays[i, 2]
            xy[i, 0], xy[i, 1] = q[0] / q[2], q[1] / q[2]
        sel = xy[use]
        cx, cy, r, r_std, c_std = fit_circle(sel[:, 0].copy(), sel[:, 1].copy())
        c[0], c[1] = cx, cy
        new = np.empty(3)
        for k in range(3):
            new[k] = rot[0, k] * cx + rot[1, k] * cy + rot[2, k]
        axis = new / math.sqrt(new[0] ** 2 + new[1] ** 2 + new[2] ** 2)
        if it == 1:
            # Start from the circle most of the outline agrees with, not the average of limb
            # and leaf edges.
            limb = limb_points(xy, f_px, 3.0 * r)
            if limb.sum() >= min_free_px and not limb.all():
                use = limb
                continue
        if it >= 2:
            res_px = np.empty(m)
            for i in range(m):
                res_px[i] = (math.sqrt((xy[i, 0] - cx) ** 2 + (xy[i, 1] - cy) ** 2) - r) * f_px
            sig = robust_sigma_about(res_px[use], 0.0)
            keep = res_px > -max(inner_trim_px, 2.5 * sig)
            if keep.sum() < min_free_px or np.array_equal(keep, use):
                break
            use = keep
    return axis, rot, xy, use, c, r, r_std, c_std


def sphere_from_cone(tan_alpha: float, front_distance: float) -> tuple[float, float]:
    """Radius R and centre distance D of a sphere whose tangent cone has half-angle ``alpha``
    and whose nearest surface point on the axis is ``front_distance`` from the camera.

    ``sin(alpha) = R / D`` and ``D = front_distance + R``, so
    ``R = s * front_distance / (1 - s)`` with ``s = sin(alpha)``. Metres.
    """
    s = tan_alpha / math.sqrt(1.0 + tan_alpha**2)
    radius = s * front_distance / (1.0 - s)
    return radius, front_distance + radius
