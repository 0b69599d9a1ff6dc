"""Apple3D's own sphere measurement on the fused masked cloud (the video road's baseline).

:func:`paper_ransac_spheres` runs :func:`pomona.fit.detect_spheres` with Apple3D's 3 mm inlier
distance, 6 mm sampling and least support of a third of :func:`points_per_fruit` (the median over
keyframes of the cloud points reprojected into each fruit instance's mask), and
:func:`paper_lsq_spheres` is its least-squares fit per labelled cluster. The cloud is
:func:`pomona.video.dense.dense_fruit_cloud`'s (or any (N, 3) world points, metres).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from pomona._rng import RngLike, as_rng
from pomona.errors import FitError, InputError
from pomona.fit import RansacParams, SphereFit, detect_spheres, fit_sphere_lsq
from pomona.video.dense import DenseView, FruitCloud

log = logging.getLogger(__name__)

__all__ = ["PaperRansacConfig", "paper_lsq_spheres", "paper_ransac_spheres", "points_per_fruit"]


@dataclass(frozen=True)
class PaperRansacConfig:
    """Apple3D's multi-sphere RANSAC on the fused masked cloud.

    Attributes:
        max_distance_m: maximum distance to the primitive (inlier threshold): 3 mm.
        sampling_resolution_m: sampling resolution: 6 mm.
        support_fraction: least support per primitive as a fraction of the points per fruit:
            1/3.
        radius_bounds_m: radii a fruit may have, metres.
        component_link_m: the cloud is split into parts connected within this distance (on a
            grid of ``sampling_resolution_m``) and each part searched on its own, the way the
            paper's RANSAC (Schnabel et al.'s, in CloudCompare) samples locally; None searches
            the whole cloud at once.
        max_spheres: most spheres per part.
    """

    max_distance_m: float = 0.003
    sampling_resolution_m: float = 0.006
    support_fraction: float = 1.0 / 3.0
    radius_bounds_m: tuple[float, float] = (0.015, 0.09)
    component_link_m: float | None = 0.012
    max_spheres: int = 20

    def __post_init__(self) -> None:
        if not (self.max_distance_m > 0 and self.sampling_resolution_m > 0):
            raise InputError("PaperRansacConfig: distances must be positive metres")
        if not 0 < self.support_fraction <= 1:
            raise InputError(
                "PaperRansacConfig: support_fraction must lie in (0, 1], got "
                f"{self.support_fraction}"
            )
        if self.component_link_m is not None and not self.component_link_m > 0:
            raise InputError("PaperRansacConfig: component_link_m must be > 0 or None")


def _points_of(cloud) -> np.ndarray:
    p = cloud.points if isinstance(cloud, FruitCloud) else cloud
    p = np.asarray(p, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise InputError(f"expected (N, 3) cloud points in metres, got shape {p.shape}")
    return p


def points_per_fruit(
    cloud: FruitCloud | np.ndarray,
    views: Sequence[DenseView],
    masks: Sequence[np.ndarray] | None = None,
) -> float:
    """Apple3D's points per apple: the median over keyframes and their fruit instances of the
    number of cloud points that project into the instance's mask (no visibility test, as in the
    paper; instances with no point count as 0).

    Args:
        cloud: the fused cloud or its (N, 3) world points, metres.
        views: the keyframes (their poses and intrinsics).
        masks: per view either an (H, W) integer instance map (0: none) or a (K, H, W) bool stack
            of instance masks; default: each view's ``instance_ids``.

    Raises:
        InputError: a view without instances to count, masks of the wrong shape or number, no
            instance in any view.
    """
    p = _points_of(cloud)
    if masks is not None and len(masks) != len(views):
        raise InputError(f"points_per_fruit: {len(masks)} masks for {len(views)} views")
    counts: list[np.ndarray] = []
    for i, v in enumerate(views):
        m = v.instance_ids if masks is None else np.asarray(masks[i])
        if m is None:
            raise InputError(
                f"points_per_fruit: keyframe '{v.name}' has no instance map; pass masks"
            )
        stack = _instance_stack(m, v)
        if not len(stack):
            continue
        xc = v.to_cam(p)
        front = xc[:, 2] > 1e-6
        uv = np.rint(v.intrinsics.project(xc[front])).astype(np.int64)
        ok = (uv[:, 0] >= 0) & (uv[:, 0] < v.intrinsics.width)
        ok &= (uv[:, 1] >= 0) & (uv[:, 1] < v.intrinsics.height)
        uv = uv[ok]
        counts.append(np.array([np.count_nonzero(s[uv[:, 1], uv[:, 0]]) for s in stack]))
    if not counts or not sum(len(c) for c in counts):
        raise InputError("points_per_fruit: no fruit instance in any keyframe's masks")
    return float(np.median(np.concatenate(counts)))


def _instance_stack(m: np.ndarray, v: DenseView) -> list[np.ndarray]:
    h, w = v.mask.shape
    if m.ndim == 2 and m.shape == (h, w) and np.issubdtype(m.dtype, np.integer):
        return [m == k for k in np.unique(m[m > 0])]
    if m.ndim == 3 and m.shape[1:] == (h, w):
        return [s.astype(bool) for s in m if s.any()]
    raise InputError(
        f"points_per_fruit: the masks of keyframe '{v.name}' must be an ({h}, {w}) integer map "
        f"or a (K, {h}, {w}) bool stack, got {m.shape} {m.dtype}"
    )


def _components(p: np.ndarray, config: PaperRansacConfig) -> list[np.ndarray]:
    """Index arrays of the parts of the cloud connected within ``component_link_m``."""
    if config.component_link_m is None:
        return [np.arange(len(p))]
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import cKDTree

    keys = np.floor((p - p.min(0)) / config.sampling_resolution_m).astype(np.int64)
    cells, inverse = np.unique(keys, axis=0, return_inverse=True)
    inverse = inverse.ravel()
    cent = np.stack([np.bincount(inverse, weights=p[:, d]) for d in range(3)], 1)
    cent /= np.bincount(inverse)[:, None]
    pairs = cKDTree(cent).query_pairs(config.component_link_m, output_type="ndarray")
    graph = coo_matrix(
        (np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(len(cells), len(cells))
    )
    _, comp = connected_components(graph, directed=False)
    point_comp = comp[inverse]
    order = np.argsort(point_comp, kind="stable")
    splits = np.nonzero(np.diff(point_comp[order]))[0] + 1
    return np.split(order, splits)


def paper_ransac_spheres(
    cloud_points: FruitCloud | np.ndarray,
    points_per_fruit: float,
    config: PaperRansacConfig | None = None,
    *,
    rng: RngLike = 0,
) -> list[SphereFit]:
    """Apple3D's baseline: multi-sphere RANSAC (:func:`pomona.fit.detect_spheres`) with a 3 mm
    inlier distance, 6 mm sampling and least support ``points_per_fruit * support_fraction``.

    Args:
        cloud_points: the fused cloud or its (N, 3) world points, metres.
        points_per_fruit: :func:`points_per_fruit` of that cloud.
        config: :class:`PaperRansacConfig`.
        rng: generator, seed or None.

    Returns:
        Spheres (``method="multi"``), most inliers first; ``inliers`` over the whole input.

    Raises:
        InputError: a non-positive points per fruit; points not (N, 3).
    """
    config = config or PaperRansacConfig()
    p = _points_of(cloud_points)
    if not (math.isfinite(points_per_fruit) and points_per_fruit > 0):
        raise InputError(
            f"paper_ransac_spheres: points_per_fruit must be > 0, got {points_per_fruit}; "
            "the cloud has no point inside any fruit mask"
        )
    need = max(4, math.ceil(points_per_fruit * config.support_fraction))
    params = RansacParams(
        max_distance=config.max_distance_m,
        sampling_resolution=config.sampling_resolution_m,
        min_support=need,
        radius_bounds=config.radius_bounds_m,
    )
    gen = as_rng(rng)
    out: list[SphereFit] = []
    for idx in _components(p, config) if len(p) else []:
        if len(idx) < need:
            continue
        try:
            found = detect_spheres(p[idx], params, max_spheres=config.max_spheres, rng=gen)
        except (InputError, FitError) as exc:
            log.debug("paper RANSAC: a part of %d points gave no sphere (%s)", len(idx), exc)
            continue
        for s in found:
            inl = np.zeros(len(p), bool)
            inl[idx[s.inliers]] = True
            out.append(
                SphereFit(s.center, s.radius, inl, s.rmse, s.center_std, s.radius_std, len(p),
                          s.method)
            )  # fmt: skip
    out.sort(key=lambda s: -s.n_inliers)
    return out


def paper_lsq_spheres(
    points: FruitCloud | np.ndarray, labels: np.ndarray, *, min_points: int = 20
) -> dict[int, SphereFit]:
    """The paper's LSF: one least-squares sphere (:func:`pomona.fit.fit_sphere_lsq`) per label.

    Args:
        points: the cloud or its (N, 3) world points, metres.
        labels: (N,) integer cluster label per point (e.g. the fruit each belongs to after the
            association of instances); negative labels are ignored.
        min_points: labels with fewer points are skipped.

    Returns:
        label -> sphere (``method="lsq"``), for every label that could be fitted.
    """
    p = _points_of(points)
    lab = np.asarray(labels).reshape(-1)
    if lab.shape != (len(p),) or not np.issubdtype(lab.dtype, np.integer):
        raise InputError(f"paper_lsq_spheres: labels must be ({len(p)},) integers, got {lab.shape}")
    out: dict[int, SphereFit] = {}
    for k in np.unique(lab[lab >= 0]):
        sel = lab == k
        if np.count_nonzero(sel) < max(min_points, 4):
            continue
        try:
            out[int(k)] = fit_sphere_lsq(p[sel])
        except (InputError, FitError) as exc:
            log.debug("paper LSF: label %d gave no sphere (%s)", k, exc)
    return out
