"""The sizing stage: size and locate one fruit from its mask, its registered depth and its points.

Two readings are made and weighed by their uncertainties:

* **Silhouette + depth** (:mod:`pomona.rgbd.outline`): the free edges of the mask bound the cone
  of rays tangent to the fruit, and the interior depth gives the distance of its centre.
* **3D sphere**: RANSAC on the fruit's points under the size prior (:mod:`pomona.fit`), for fruits
  whose outline is too occluded to use.

Which reading sizes the fruit, and what is stated of its uncertainty, is the sizing rule of
:mod:`pomona.rgbd.fusion`; the frame's size distribution then helps the poorly measured fruits
(:mod:`pomona.rgbd.population`). Mask trimming is :mod:`pomona.rgbd.trim`, the options
:class:`pomona.rgbd.sizing_config.SizingConfig`; their public names stay importable from here.

Units: metres and radians; camera frame (OpenCV).
"""

from __future__ import annotations

import logging
from dataclasses import replace

import numpy as np

from pomona._rng import as_rng
from pomona.camera import CameraIntrinsics
from pomona.errors import PomonaError
from pomona.fit import RansacParams, SphereFit, fit_sphere_ransac
from pomona.records import size_confidence
from pomona.rgbd.candidate import Candidate
from pomona.rgbd.estimate import FruitEstimate
from pomona.rgbd.flatness import is_flat
from pomona.rgbd.fusion import center_prior, size_fruit
from pomona.rgbd.leaf_trim import trim_green
from pomona.rgbd.outline import one_surface, outline_only, outline_reading, usable_silhouette
from pomona.rgbd.population import (
    shrink_to_population,
    state_disagreement,
    state_mask_edge,
    state_tall_doubt,
)
from pomona.rgbd.sizing_config import SizingConfig
from pomona.rgbd.sphere import SizePrior
from pomona.rgbd.trim import trim_to_sphere

log = logging.getLogger(__name__)

__all__ = [
    "FruitEstimate",
    "SizePrior",
    "SizingConfig",
    "measure_fruit_rgbd",
    "measuring_params",
    "reusable_sphere",
    "shrink_to_population",
    "size_confidence",
    "sphere_reading",
    "state_disagreement",
    "state_mask_edge",
    "state_tall_doubt",
    "trim_to_sphere",
    "unbounded_sphere",
]


def measure_fruit_rgbd(
    mask: np.ndarray,
    depth_m: np.ndarray,
    intrinsics: CameraIntrinsics,
    points: np.ndarray | None = None,
    *,
    occupied: np.ndarray | None = None,
    color: np.ndarray | None = None,
    config: SizingConfig | None = None,
    sphere: SphereFit | None = None,
    rng=None,
) -> FruitEstimate | None:
    """Locate and size one fruit; ``None`` when neither reading is possible.

    Args:
        mask: (H, W) bool pixels of this fruit in the colour image.
        depth_m: (H, W) float registered depth, metres (0 or NaN where missing).
        intrinsics: of the colour image.
        points: (N, 3) camera-frame points of the fruit (its cluster), metres; by default the
            back-projected depth inside the mask.
        occupied: (H, W) bool, pixels of other fruits (to tell occluded edges).
        color: (H, W, 3) uint8 RGB: the outline is moved onto its colour edges
            (``config.snap_edges``).
        sphere: the measuring sphere, where an earlier stage has fitted it already to these
            ``points`` (:func:`reusable_sphere`); else it is fitted here (:func:`sphere_reading`).
    """
    cfg = config or SizingConfig()
    depth_m = np.asarray(depth_m, dtype=float)
    if points is None:
        points = intrinsics.backproject(depth_m, mask)
    if color is not None and cfg.leaf_green_a > 0:
        # Leaf-green regions of the mask (a leaf in front of the fruit, a leaf bit beside it)
        # hide the fruit: out of its outline, and their edge is no limb.
        mask, leaf = trim_green(mask, color, cfg.leaf_green_a)
        if leaf.any():
            occupied = leaf if occupied is None else occupied | leaf

    sph = sphere if sphere is not None else sphere_reading(points, cfg, rng)
    sph = unbounded_sphere(sph, points, cfg)
    if sph is not None and cfg.use_silhouette:
        # The outline is the colour mask's: regions of it whose depth is off the fruit's sphere
        # (a neighbour or background the mask ran onto) would read the fruit large.
        mask = trim_to_sphere(mask, depth_m, intrinsics, sph, cfg.trim)
    surface = one_surface(points, cfg)
    # A sphere on points that are one surface is a prior on the outline's centre, and lets the
    # depth size a fruit whose outline no fruit has.
    prior = center_prior(sph, cfg) if surface else None
    sil = usable_silhouette(
        mask, depth_m, intrinsics, occupied, color, cfg, prior, sph is not None and surface
    )
    outline = outline_reading(sil, mask, depth_m, intrinsics, cfg) if sil is not None else None
    if outline is None and sil is not None and not surface:
        # No interior depth, and the mask's points scatter over more than a fruit's depth (a dark
        # fruit's missing returns, with background and flying pixels in them): placed by the
        # median of those points it would be metres off. The outline alone locates it.
        return outline_only(sil, len(points), cfg)
    est = size_fruit(outline, sil, sph, points, mask, intrinsics, cfg)
    if est is not None and cfg.flat_max_share > 0 and _flat(points, est, cfg):
        log.debug("flat where a fruit of %.0f mm would bulge: left out", 1000 * est.diameter)
        return None
    return est


def _flat(points: np.ndarray, est: FruitEstimate, cfg: SizingConfig) -> bool:
    """Whether ``points`` are too flat for the fruit ``est`` (a leaf; ``cfg.flat_max_share``)."""
    noise = cfg.ransac_max_distance / 3.0
    return is_flat(
        points,
        est.center,
        est.radius,
        noise,
        min_sigmas=cfg.flat_min_sigmas,
        max_share=cfg.flat_max_share,
    )


def measuring_params(cfg: SizingConfig) -> RansacParams:
    """The RANSAC parameters of the measuring sphere (:func:`sphere_reading`)."""
    return cfg.ransac(min_support_fraction=cfg.sphere_support, local_optimisation=False)


def sphere_reading(points: np.ndarray, cfg: SizingConfig, rng) -> SphereFit | None:
    """The measuring sphere: RANSAC under the size prior (:func:`measuring_params`) on (at most
    ``cfg.max_fit_points`` of) the fruit's (N, 3) points, or None (too few points, no sphere)."""
    if len(points) < cfg.min_points:
        return None
    rng = as_rng(rng)
    if len(points) > cfg.max_fit_points:
        points = points[rng.choice(len(points), cfg.max_fit_points, replace=False)]
    try:
        return fit_sphere_ransac(points, measuring_params(cfg), rng=rng)
    except PomonaError as exc:
        log.debug("sphere fit failed: %s", exc)
        return None


def unbounded_sphere(sph: SphereFit | None, points: np.ndarray, cfg: SizingConfig):
    """``sph``, a sphere fitted under the size prior's radius bounds, or where it lies near the
    largest radius, the sphere fitted to ``points`` up to twice that radius, if that one says
    clearly (by more than twice its radius's standard error) that the fruit's radius lies beyond
    it: a fruit larger than the largest admitted size fits a sphere at that bound, which would
    size it at the range's edge. The refitted sphere, outside the range, lets the road leave the
    fruit out and say so. Unchanged otherwise (and None for None)."""
    if sph is None or len(points) < cfg.min_points:
        return sph
    lo, hi = cfg.prior.radius_bounds
    near = 0.15 * (hi - lo)
    if hi - sph.radius > near:
        return sph  # well under the largest size: not held by it
    wide = replace(measuring_params(cfg), radius_bounds=(lo, 2.0 * hi))
    try:
        free = fit_sphere_ransac(np.asarray(points, dtype=float), wide, rng=0)
    except PomonaError:
        return sph
    beyond = free.radius - hi
    if not (np.isfinite(free.radius_std) and beyond > 2.0 * free.radius_std and beyond > 0.001):
        return sph
    return replace(free, method=sph.method + "+unbounded")


def reusable_sphere(candidate: Candidate, cfg: SizingConfig) -> SphereFit | None:
    """The sphere an earlier stage fitted to ``candidate`` where :func:`sphere_reading` of its
    points would be the same estimate (the measuring parameters, on all of its points, which
    number no more than ``cfg.max_fit_points``), so that it is not fitted twice; else None."""
    n = len(candidate.points)
    if not cfg.min_points <= n <= cfg.max_fit_points:
        return None
    return candidate.sphere_for(measuring_params(cfg))
