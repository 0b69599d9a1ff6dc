"""Which points of one instance's frustum are fruit, and how many fruits they are.

Behind a 2D instance lie the fruit's points, the background seen past the mask's edge, flying
pixels, and sometimes a second fruit the segmenter merged in. This stage turns the frustum into one
group of points per fruit:

* :func:`should_cluster` says whether a frustum may hold more than one object (``cluster="auto"``,
  the default);
* :func:`cluster_frustum` runs manifold OPTICS (:mod:`pomona.rgbd.cluster`) on a voxel-thinned copy,
  keeps the clusters that are fruit, joins those one occluder cut apart (:func:`join_parts`);
* :func:`near_points` keeps, for a single fruit, every point within a fruit's radius of its median
  depth;
* :func:`split_by_spheres` splits a cluster wider than a fruit by the spheres sequential RANSAC
  finds in it (touching fruits whose surfaces meet without a gap);
* :func:`pomona.rgbd.trim.trim_foreign` takes out of the mask the regions whose depth belongs to
  none of the groups (a neighbour behind, background the colour mask ran onto);
* :func:`split_mask` shares the instance mask among the groups;
* :func:`pomona.rgbd.neck.neck_split` splits a group's mask that is two touching round fruits
  (a neck between two rim circles) where the depth could not;
* :func:`separate_fruits` does all of it for one instance;
* :func:`leftovers` finds the sizeable regions of an instance's mask that no fruit took (a fruit
  mostly hidden behind another, merged into its instance), to be separated in turn.

Each takes the stage's settings (:class:`SeparateConfig`, :class:`LeftoverConfig`) and the fruit's
sphere model (:class:`pomona.rgbd.sphere.SphereModel`: its size prior and RANSAC inlier distance).
Lengths in metres.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np
from scipy import ndimage

from pomona._jit import lateral_extent, median, percentiles
from pomona.camera import CameraIntrinsics
from pomona.errors import PomonaError
from pomona.fit import detect_spheres, fit_sphere_ransac
from pomona.fit.sphere import distances
from pomona.rgbd.cluster import manifold_optics
from pomona.rgbd.frustum import Frustum
from pomona.rgbd.neck import NeckSplitConfig, neck_split
from pomona.rgbd.sphere import SizePrior, SphereModel
from pomona.rgbd.trim import MaskTrim, drop_foreign, trim_foreign, trim_mask
from pomona.segment2d.color import fruit_chromaticity
from pomona.voxels import voxel_groups

_ORIGIN = np.zeros(3)

__all__ = [
    "LeftoverConfig",
    "SeparateConfig",
    "cluster_frustum",
    "drop_foreign",
    "join_parts",
    "leftovers",
    "near_points",
    "separate_fruits",
    "should_cluster",
    "split_by_spheres",
    "split_mask",
    "trim_foreign",
    "trim_mask",
]


@dataclass(frozen=True)
class SeparateConfig:
    """Options of the separation of an instance's frustum into fruits.

    Attributes:
        cluster: "auto" (default) runs manifold OPTICS on the frustums that may hold more than
            one object (a mask wider than a fruit can be, or far from convex and wider than most,
            or points spread deeper than one fruit at its range); on the benchmark it gives the
            same results as True (every frustum, as the paper does) in about half the clustering
            time. False: never (each mask's points near its median depth are one fruit).
        cluster_voxel: frustums are thinned to one point per voxel of this edge for clustering
            (labels go back to every point through its voxel).
        max_cluster_points: at most this many voxel points go into OPTICS (random subset).
        split_solidity, split_min_extent: masks wider than ``split_min_extent`` (metres, the
            longer side of the box at the fruit's range) whose area over their convex hull's is
            below ``split_solidity`` may be two or more fruits (``cluster="auto"``).
        depth_percentiles, second_surface: ``cluster="auto"`` also clusters a frustum whose
            depths between these two percentiles spread over more than ``second_surface``
            times the largest fruit diameter (a second surface at fruit range, behind the
            first) ...
        max_width: ... or whose mask is wider than this many largest fruit diameters.
        sphere_split: a cluster wider than ``split_min_extent`` is searched for several spheres
            (touching fruits whose surfaces meet without a gap OPTICS could see).
        join_depth: clusters whose median depths differ by less (metres) and that together are
            no wider than ``split_min_extent`` are one fruit cut apart by an occluder.
        optics_min_samples, optics_max_eps, optics_n_neighbors: manifold OPTICS parameters.
        optics_eps: reachability threshold that separates clusters.
        min_cluster_share: OPTICS clusters with under this share of the largest one's points
            are not fruit (the nearest of the rest is, and those about as near).
        split_min_fraction: a second cluster becomes a fruit of its own only with at least this
            share of the largest fruit cluster's points.
        split_min_points: clusters of fewer points are not searched for several spheres.
        min_sphere_share: least share of a merged cluster's points a sphere needs to be one of
            its fruits (four touching fruits, one mostly hidden, give shares down to about a
            tenth).
        max_spheres: most spheres looked for in one cluster.
        split_depth: a part of a split cluster still wider than a fruit is split again this many
            more times.
        apart_factor: two fitted spheres are two fruits only when their centres lie more than
            this many times the sum of their radii apart (fruits side by side are about a
            diameter apart; spheres closer are two readings of one fruit).
        assign_distance: a point goes to the sphere it lies on within this many inlier
            distances.
        min_chroma_gap: least distance (a*, b* units) between the two colours of a cluster for
            them to be two fruits (a red fruit's and a yellow one's differ by about 40) ...
        min_colour_inliers: ... and least share of one colour's points on its sphere (one
            colour at least must be one clean fruit; the other may be two, split again).
        colour_min_points, colour_support: each colour needs this many points (or
            ``min_sphere_share`` of the cluster's) and its sphere this share of them as inliers.
        trim: which regions of the mask whose depth belongs to no fruit group leave it
            (:func:`pomona.rgbd.trim.trim_foreign`).
        colour_agreement, colour_min_chroma, colour_yellow_offset: the fruits separated from
            a region an instance's fruits left (:func:`leftovers`) whose share of
            fruit-coloured pixels (fruit chromaticity,
            :func:`pomona.segment2d.color.fruit_chromaticity` "auto" with this yellow offset,
            at least ``colour_min_chroma``) is under ``colour_agreement`` of the whole
            instance's are not fruit (a leaf in front of the fruit; 0: keep all).
        neck: a fruit's mask that is two touching round lobes on two rim circles is two fruits
            (:func:`pomona.rgbd.neck.neck_split`; each needs ``split_min_points`` points).
    """

    cluster: bool | str = "auto"
    cluster_voxel: float = 0.006
    max_cluster_points: int = 1500
    split_solidity: float = 0.9
    split_min_extent: float = 0.1
    depth_percentiles: tuple[float, float] = (5.0, 90.0)
    second_surface: float = 0.35
    max_width: float = 1.1
    sphere_split: bool = True
    join_depth: float = 0.03
    optics_min_samples: int = 8
    optics_max_eps: float = 0.02
    optics_n_neighbors: int = 8
    optics_eps: float = 0.012
    min_cluster_share: float = 0.15
    split_min_fraction: float = 0.25
    split_min_points: int = 60
    min_sphere_share: float = 0.12
    max_spheres: int = 4
    split_depth: int = 2
    apart_factor: float = 0.8
    assign_distance: float = 3.0
    min_chroma_gap: float = 15.0
    min_colour_inliers: float = 0.8
    colour_min_points: int = 60
    colour_support: float = 0.5
    trim: MaskTrim = field(default_factory=MaskTrim)
    colour_agreement: float = 0.5
    colour_min_chroma: float = 15.0
    colour_yellow_offset: float = 12.0
    neck: NeckSplitConfig = field(default_factory=NeckSplitConfig)


@dataclass(frozen=True)
class LeftoverConfig:
    """Options of :func:`leftovers` (the fruits in what the found fruits left of a mask).

    Attributes:
        min_fraction: a region of an instance that none of its fruits took is tried as a fruit
            of its own when its area at its depth is at least this share of the smallest prior
            fruit's disc (0: never).
        min_points: and when it holds at least this many depth points.
    """

    min_fraction: float = 1.0
    min_points: int = 20


def split_mask(mask: np.ndarray, pixels: np.ndarray, labels: np.ndarray) -> list[np.ndarray]:
    """Partition ``mask`` among the labelled pixels' clusters (nearest labelled pixel wins)."""
    seeds = np.zeros(mask.shape, np.int32)
    seeds[pixels[:, 1], pixels[:, 0]] = labels + 1
    _, (iy, ix) = ndimage.distance_transform_edt(seeds == 0, return_indices=True)
    owner = seeds[iy, ix]
    return [mask & (owner == k + 1) for k in np.unique(labels)]


def _fruit_clusters(
    points: np.ndarray, labels: np.ndarray, cfg: SeparateConfig, prior: SizePrior
) -> list[np.ndarray]:
    """Which clusters of a frustum are fruit: index arrays into ``points``.

    The nearest sizeable cluster is fruit; further clusters are fruits too when they are about as
    near (within a fruit's largest radius of it) and large enough; the rest is background seen
    through the mask (leaves behind, flying pixels).
    """
    groups = [np.flatnonzero(labels == k) for k in np.unique(labels[labels >= 0])]
    groups = [g for g in groups if len(g) >= cfg.optics_min_samples]
    if not groups:
        return [np.arange(len(points))]
    dist = [float(median(distances(points[g], _ORIGIN))) for g in groups]
    sizes = [len(g) for g in groups]
    big = max(sizes)
    cand = [i for i in range(len(groups)) if sizes[i] >= cfg.min_cluster_share * big]
    near = min(dist[i] for i in cand)
    rmax = 0.5 * prior.max_diameter
    fruit = [i for i in cand if dist[i] <= near + rmax]
    top = max(sizes[i] for i in fruit)
    return [groups[i] for i in fruit if sizes[i] >= cfg.split_min_fraction * top]


def _solidity(mask: np.ndarray) -> float:
    """Mask area over the area of its convex hull, in (0, 1]."""
    pts = cv2.findNonZero(mask.astype(np.uint8))
    hull = cv2.convexHull(pts)
    return float(np.count_nonzero(mask)) / max(
        cv2.contourArea(hull) + 0.5 * cv2.arcLength(hull, True), 1.0
    )


def should_cluster(
    mask: np.ndarray,
    points: np.ndarray,
    intrinsics: CameraIntrinsics,
    cfg: SeparateConfig,
    prior: SizePrior,
    near: np.ndarray | None = None,
) -> bool:
    """Whether a frustum may hold more than one object at fruit range (``cfg.cluster``);
    ``near``: :func:`near_points` of ``points`` if the caller has them."""
    if cfg.cluster in (False, "never"):
        return False
    if len(points) < 3 * cfg.optics_min_samples:
        return False
    if cfg.cluster is True or cfg.cluster == "always":
        return True
    dmax = prior.max_diameter
    z = points[near_points(points, prior) if near is None else near, 2]
    z_lo, z_hi = percentiles(z, np.asarray(cfg.depth_percentiles, dtype=np.float64))
    if z_hi - z_lo > cfg.second_surface * dmax:  # a second surface at fruit range, behind
        return True
    _x, _y, bw, bh = cv2.boundingRect(np.ascontiguousarray(mask, dtype=bool).view(np.uint8))
    extent = max(bw, bh)
    f_px = 0.5 * (intrinsics.fx + intrinsics.fy)
    extent_m = extent * z_lo / f_px
    if extent_m > cfg.max_width * dmax:  # wider than a fruit can be
        return True
    # Wider than most single fruits and far from convex: two or more side by side.
    return extent_m > cfg.split_min_extent and _solidity(mask) < cfg.split_solidity


def near_points(points: np.ndarray, prior: SizePrior) -> np.ndarray:
    """Indices of the centre-view points within a fruit's largest radius of the median depth:
    what lies farther (the background seen past the mask's edge, flying pixels of a leaf in
    front) is not this fruit."""
    z = points[:, 2]
    return np.flatnonzero(np.abs(z - median(z)) <= 0.5 * prior.max_diameter)


def cluster_frustum(
    points: np.ndarray,
    points_cam: np.ndarray,
    cfg: SeparateConfig,
    prior: SizePrior,
    rng: np.random.Generator,
) -> list[np.ndarray]:
    """Manifold OPTICS on a voxel-thinned frustum: index arrays of the fruit clusters.

    Args:
        points: (N, 3) centre-view points, metres; points_cam: the same in the camera frame.
    """
    first, inverse, _counts = voxel_groups(np.floor(points / cfg.cluster_voxel))
    reps = first
    if len(reps) > cfg.max_cluster_points:
        reps = np.sort(rng.choice(reps, cfg.max_cluster_points, replace=False))
    if len(reps) < 3 * cfg.optics_min_samples:
        return [np.arange(len(points))]
    res = manifold_optics(
        points[reps],
        min_samples=cfg.optics_min_samples,
        max_eps=cfg.optics_max_eps,
        n_neighbors=cfg.optics_n_neighbors,
        eps=cfg.optics_eps,
    )
    # Every point takes the label of its voxel's representative (-1 where it was left out).
    voxel_label = np.full(len(first), -1)
    rep_voxel = inverse[reps]
    voxel_label[rep_voxel] = res.labels
    labels = voxel_label[inverse]
    if (labels < 0).all():
        return [np.arange(len(points))]
    groups = join_parts(points_cam, _fruit_clusters(points_cam, labels, cfg, prior), cfg)
    if len(groups) == 1:
        # One fruit: OPTICS has told it from what lies behind; its points are all those at its
        # depth (cluster noise at its rim included).
        return [near_points(points, prior)]
    return groups


def join_parts(
    points_cam: np.ndarray, groups: list[np.ndarray], cfg: SeparateConfig
) -> list[np.ndarray]:
    """Join clusters at one depth (medians within ``cfg.join_depth``) that together are no wider
    than ``cfg.split_min_extent``: the parts of one fruit a leaf across it cut apart (two fruits
    side by side are wider)."""
    groups = sorted(groups, key=len, reverse=True)
    out: list[np.ndarray] = []
    for g in groups:
        zg = float(median(points_cam[g, 2]))
        for k, h in enumerate(out):
            if abs(float(median(points_cam[h, 2])) - zg) > cfg.join_depth:
                continue
            u = np.concatenate([h, g])
            if lateral_extent(points_cam[u]) <= cfg.split_min_extent:
                out[k] = np.sort(u)
                break
        else:
            out.append(g)
    return out


def _apart(a, b, factor: float) -> bool:
    """Whether two fitted spheres are two fruits: fruits side by side are about a diameter
    apart; spheres closer than ``factor`` times the sum of their radii are two readings of one
    fruit."""
    return bool(np.linalg.norm(a.center - b.center) > factor * (a.radius + b.radius))


def _colour_spheres(
    p: np.ndarray, ab: np.ndarray, params, rng: np.random.Generator, cfg: SeparateConfig
) -> list:
    """Two spheres of a cluster whose points fall into two colours (a yellow fruit and a red one
    behind it, which one larger sphere can bridge), or ``[]``.

    The points' (a*, b*) split in two by 2-means; each colour's points are fitted with a sphere
    of their own, and the two are two fruits only if their centres lie as far apart as two
    fruits side by side: the two colours of one bicoloured fruit lie on one sphere."""
    ab = np.asarray(ab, dtype=np.float64)
    axis = ab - ab.mean(axis=0)
    _u, _s, vt = np.linalg.svd(axis, full_matrices=False)
    t = axis @ vt[0]
    centres = np.stack(
        [ab[t <= np.percentile(t, 25)].mean(0), ab[t >= np.percentile(t, 75)].mean(0)]
    )
    for _ in range(10):
        side = np.linalg.norm(ab - centres[0], axis=1) > np.linalg.norm(ab - centres[1], axis=1)
        if side.all() or not side.any():
            return []
        centres = np.stack([ab[~side].mean(0), ab[side].mean(0)])
    if float(np.linalg.norm(centres[0] - centres[1])) < cfg.min_chroma_gap:
        return []
    spheres = []
    for part in (~side, side):
        if np.count_nonzero(part) < max(cfg.colour_min_points, cfg.min_sphere_share * len(p)):
            return []
        try:
            spheres.append(fit_sphere_ransac(p[part], params, rng=rng))
        except PomonaError:
            return []
    a, b = spheres
    if not _apart(a, b, cfg.apart_factor):
        return []
    if max(a.inliers.mean(), b.inliers.mean()) < cfg.min_colour_inliers:
        return []  # neither colour's points make one fruit: the split would be a guess
    return spheres


def split_by_spheres(
    points_cam: np.ndarray,
    group: np.ndarray,
    cfg: SeparateConfig,
    sphere: SphereModel,
    rng: np.random.Generator,
    *,
    depth: int | None = None,
    chroma: np.ndarray | None = None,
) -> list[np.ndarray]:
    """Touching fruits that OPTICS left as one cluster (their surfaces meet without a gap): the
    spheres found in it by sequential RANSAC (:func:`pomona.fit.detect_spheres`, Apple3D's fruit
    composition), each point to the sphere it lies on; a part still wider than a fruit is split
    again (``depth`` more times, default ``cfg.split_depth``). Where RANSAC finds one sphere and
    ``chroma`` (N, 2) gives the frustum's points' a*, b*, a cluster of two colours that lie on
    two spheres is two fruits (:func:`_colour_spheres`). Returns index arrays into the frustum
    (``[group]`` when the cluster is one fruit)."""
    depth = cfg.split_depth if depth is None else depth
    if len(group) < cfg.split_min_points:
        return [group]
    p = points_cam[group]
    if lateral_extent(p) <= cfg.split_min_extent:
        return [group]
    if len(p) > sphere.max_fit_points * 2:
        sub = rng.choice(len(p), sphere.max_fit_points * 2, replace=False)
    else:
        sub = np.arange(len(p))
    params = sphere.ransac(min_support_fraction=cfg.min_sphere_share)
    try:
        spheres = detect_spheres(p[sub], params, max_spheres=cfg.max_spheres, rng=rng)
    except PomonaError:
        return [group]
    kept: list = []
    for sph in spheres:
        if all(_apart(sph, k, cfg.apart_factor) for k in kept):
            kept.append(sph)
    spheres = kept
    if len(spheres) < 2 and chroma is not None:
        half = sphere.ransac(min_support_fraction=cfg.colour_support)
        # Its own stream: a rejected hypothesis leaves the others' draws as they were.
        spheres = _colour_spheres(p[sub], chroma[group[sub]], half, rng.spawn(1)[0], cfg)
    if len(spheres) < 2:
        return [group]
    resid = np.stack([np.abs(distances(p, s.center) - s.radius) for s in spheres])
    owner = np.argmin(resid, axis=0)
    near = resid.min(axis=0) < cfg.assign_distance * params.max_distance
    out = [group[(owner == k) & near] for k in range(len(spheres))]
    out = [g for g in out if len(g) >= cfg.optics_min_samples]
    if not out or depth <= 0:
        return out or [group]
    return [
        h
        for g in out
        for h in split_by_spheres(points_cam, g, cfg, sphere, rng, depth=depth - 1, chroma=chroma)
    ]


def separate_fruits(
    frustum: Frustum,
    mask: np.ndarray,
    camera: CameraIntrinsics,
    cfg: SeparateConfig,
    sphere: SphereModel,
    rng: np.random.Generator,
    chroma: np.ndarray | None = None,
    instance: np.ndarray | None = None,
) -> list[tuple[np.ndarray, np.ndarray]]:
    """The fruits behind one instance: ``(mask, point indices)`` each.

    Args:
        frustum: the instance's frustum (:func:`pomona.rgbd.frustum.frustum_points`) in ``camera``.
        mask: (h, w) bool, the instance's mask in the same image (window) as ``frustum``.
        camera: that image's intrinsics.
        cfg: the stage's options; sphere: the fruit's sphere model (size prior, RANSAC).
        chroma: (h, w, 2) a*, b* of that image (:func:`pomona.rgbd.grow.ab_channels`), to tell two
            fruits of different colours apart where one sphere bridges them, and to check the
            colour of the fruits found in a leftover region (None: neither).
        instance: (h, w) bool, the whole instance's mask where ``mask`` is a region its fruits
            left (:func:`leftovers`): the fruits found there must agree with its colour
            (``cfg.colour_agreement``; None: ``mask`` is the instance, no colour check).

    Returns:
        One ``(mask, indices)`` per fruit: its share of ``mask`` and the indices of its points in
        ``frustum``; the background seen past the mask's edge belongs to none.
    """
    prior = sphere.prior
    near = near_points(frustum.points, prior)
    if should_cluster(mask, frustum.points, camera, cfg, prior, near):
        groups = cluster_frustum(frustum.points, frustum.points_cam, cfg, prior, rng)
    else:
        groups = [near]
    if cfg.sphere_split:
        ab = None if chroma is None else chroma[frustum.pixels[:, 1], frustum.pixels[:, 0]]
        groups = [
            part
            for g in groups
            for part in split_by_spheres(frustum.points_cam, g, cfg, sphere, rng, chroma=ab)
        ]
    mask = trim_foreign(mask, frustum, groups, cfg.trim)
    if len(groups) == 1:
        parts = [(mask, groups[0])]
    else:
        lab = np.full(len(frustum.points_cam), -1)
        for k, g in enumerate(groups):
            lab[g] = k
        keep = lab >= 0
        parts = list(zip(split_mask(mask, frustum.pixels[keep], lab[keep]), groups, strict=True))
    parts = [p for m, g in parts for p in _split_neck(m, g, frustum, cfg)]
    return parts if instance is None else _fruit_coloured(parts, instance, chroma, cfg)


def _fruit_share(chroma: np.ndarray, mask: np.ndarray, cfg: SeparateConfig) -> float:
    """The share of ``mask``'s pixels of fruit colour (:func:`pomona.segment2d.color.
    fruit_chromaticity`, "auto", at least ``cfg.colour_min_chroma``); ``chroma`` (h, w, 2)
    uint8 a*, b* (OpenCV's scale)."""
    ab = chroma[mask].astype(np.float32) - 128.0
    lab = np.concatenate([np.zeros((len(ab), 1), np.float32), ab], axis=1)
    c = fruit_chromaticity(lab, "auto", cfg.colour_yellow_offset)
    return float(np.mean(c >= cfg.colour_min_chroma)) if len(c) else 0.0


def _fruit_coloured(parts, mask: np.ndarray, chroma, cfg: SeparateConfig):
    """The ``parts`` of an instance (``mask``) whose colour agrees with it: a part's share of
    fruit-coloured pixels at least ``cfg.colour_agreement`` of the instance's (a leaf in front
    of the fruit, the nearest surface behind the mask, is not fruit)."""
    if chroma is None or cfg.colour_agreement <= 0:
        return parts
    whole = _fruit_share(chroma, mask, cfg)
    return [
        (m, g) for m, g in parts if _fruit_share(chroma, m, cfg) >= cfg.colour_agreement * whole
    ]


def _split_neck(
    mask: np.ndarray, group: np.ndarray, frustum: Frustum, cfg: SeparateConfig
) -> list[tuple[np.ndarray, np.ndarray]]:
    """One fruit's ``(mask, point indices)`` as two where its outline is two touching round
    fruits (:func:`pomona.rgbd.neck.neck_split`), each with its pixels' points."""
    parts = neck_split(mask, cfg.neck)
    if len(parts) == 1:
        return [(mask, group)]
    px = frustum.pixels[group]
    on_a = parts[0][px[:, 1], px[:, 0]]
    split = [(parts[0], group[on_a]), (parts[1], group[~on_a])]
    if min(len(g) for _m, g in split) < cfg.split_min_points:
        return [(mask, group)]
    return split


def leftovers(
    frustum: Frustum,
    left: np.ndarray,
    camera: CameraIntrinsics,
    cfg: LeftoverConfig,
    prior: SizePrior,
) -> list[tuple[np.ndarray, np.ndarray]]:
    """The sizeable regions of ``left``, the part of an instance's mask that none of the fruits
    found took: ``(region (h, w) bool, its points (N,) bool over the instance's frustum)`` each.

    A fruit mostly hidden behind another and merged into its instance by the 2D segmenter lies
    behind it, off its sphere: the separation and the trims of the front fruit's mask leave its
    pixels out. Such a region is a fruit candidate of its own when it holds at least
    ``cfg.min_points`` depth points and its area, at its median depth, is at least
    ``cfg.min_fraction`` of the disc of the smallest fruit the size ``prior`` allows.
    """
    if cfg.min_fraction <= 0 or not left.any():
        return []
    lab, n = ndimage.label(left, structure=np.ones((3, 3), bool))
    on = lab[frustum.pixels[:, 1], frustum.pixels[:, 0]]
    f_px = 0.5 * (camera.fx + camera.fy)
    least = cfg.min_fraction * np.pi * (0.5 * prior.min_diameter) ** 2
    out = []
    for k in range(1, n + 1):
        sel = on == k
        if np.count_nonzero(sel) < cfg.min_points:
            continue
        region = lab == k
        z = float(median(frustum.points_cam[sel, 2]))
        if np.count_nonzero(region) * (z / f_px) ** 2 >= least:
            out.append((region, sel))
    return out
