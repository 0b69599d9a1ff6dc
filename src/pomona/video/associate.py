"""Each fruit's 2D instances joined across calibrated keyframes: every fruit once.

Input: keyframes as :class:`View` (name, ``cam_from_world`` in metres, pinhole intrinsics, the
segmenter's instances), optionally sparse SfM points with, per view and instance, the indices of
the points observed inside its mask.

Method:

1. each instance's disc: the smallest circle enclosing its mask's outline (occlusion only cuts a
   mask, so a half-hidden fruit's enclosing circle is still about its silhouette), its centre's
   ray and angular radius;
2. candidate fruits from pairs of instances in two views: the midpoint of the two centre rays
   where they pass within ``gate_px + gate_radius_frac * radius`` pixels of it in both images, the
   views' rays meet at ``min_baseline_deg`` or more and the two radii that depth implies agree
   within ``size_ratio`` (pairs sharing ``min_shared_points`` SfM points pass the ray gate);
3. the candidates clustered in 3D (greedy, best-gated first, within ``cluster_frac`` of a radius);
   each cluster a fruit hypothesis (median centre, upper-quartile radius);
4. each hypothesis's support: in every view, the instance whose mask lies inside the projected
   disc of the fruit (``containment`` of its pixels within the disc widened by ``disc_pad``) and
   fills a plausible share of it (``fill_range``), at most one per view;
5. greedy: the best-supported hypothesis takes its instances, its centre triangulated again from
   all of them and its support found again among the instances still free; the next one goes on
   with what is left. Tracks that share no view and whose centres lie within ``merge_frac`` of the
   sum of their radii are one fruit seen in two stretches of the video, and are merged;
6. an instance left over that lies inside a track's disc in a view where the track has its
   instance is a fragment of that fruit (a leaf across it); the rest are fruits seen in one view
   (tracks with one member: placed along their ray at a nominal size, not sized in 3D).

:func:`outline_observations` gives a track's views as :class:`pomona.video.outline.
OutlineObservation`, the masks of fruits nearer the camera marked as occluders.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from pomona.camera import CameraIntrinsics
from pomona.errors import InputError
from pomona.segment2d import Instance
from pomona.video.cones import ray_normal_equations
from pomona.video.crops import ColorPatches, CropInstance
from pomona.video.outline import OutlineObservation, mask_outline

log = logging.getLogger(__name__)

__all__ = [
    "AssociateConfig",
    "FruitTrack",
    "View",
    "associate",
    "outline_observations",
    "outline_parts",
    "projected_disc",
    "share_in_disc",
]


@dataclass(frozen=True)
class View:
    """One calibrated keyframe and its fruit instances.

    Attributes:
        name: the keyframe's name (image file name or ``frame_NNNNN``).
        cam_from_world: (3, 4) float64, ``x_cam = R @ x_world + t``, metres.
        intrinsics: the pinhole camera (undistorted image).
        instances: the segmenter's instances in this keyframe.
    """

    name: str
    cam_from_world: np.ndarray
    intrinsics: CameraIntrinsics
    instances: tuple[Instance, ...]

    def __post_init__(self) -> None:
        cfw = np.asarray(self.cam_from_world, dtype=float)
        if cfw.shape != (3, 4) or not np.all(np.isfinite(cfw)):
            raise InputError(f"view {self.name}: cam_from_world must be a finite (3, 4) matrix")
        R = cfw[:, :3]
        if not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
            raise InputError(f"view {self.name}: cam_from_world's rotation is not a rotation")
        if not isinstance(self.intrinsics, CameraIntrinsics):
            raise InputError(f"view {self.name}: intrinsics must be a CameraIntrinsics")
        shape = (self.intrinsics.height, self.intrinsics.width)
        for k, inst in enumerate(self.instances):
            # a CropInstance's shape, not its mask (made anew, full frame, at each read)
            if tuple(inst.shape if isinstance(inst, CropInstance) else inst.mask.shape) != shape:
                raise InputError(
                    f"view {self.name}: instance {k}'s mask is {inst.mask.shape}, the image {shape}"
                )
        object.__setattr__(self, "cam_from_world", cfw)
        object.__setattr__(self, "instances", tuple(self.instances))

    @property
    def eye(self) -> np.ndarray:
        """(3,) the camera centre, world frame, metres."""
        return -self.cam_from_world[:, :3].T @ self.cam_from_world[:, 3]


@dataclass(frozen=True)
class AssociateConfig:
    """Settings of :func:`associate`.

    Attributes:
        gate_px: ray gate of a candidate pair, pixels: each centre ray passes within
            ``gate_px + gate_radius_frac * radius`` of the pair's midpoint in its image.
        gate_radius_frac: the gate's share of the instance's radius (an occluded mask's disc
            centre is off by part of a radius).
        min_baseline_deg: least angle between two views' rays for a pair to give a depth.
        size_ratio: most ratio between the radii a pair's two discs imply at its depth.
        diameter_range_m: (min, max) plausible fruit diameters, metres; candidates further than
            a factor 1.3 outside are dropped.
        cluster_frac: candidates within this share of a radius of a seed join its cluster.
        containment: least share of an instance's pixels within the fruit's projected disc for it
            to support the fruit.
        disc_pad: the disc is widened to ``disc_pad[0] * radius + disc_pad[1]`` pixels for it.
        fill_range: (min, max) of the instance's area over the disc's: occlusion leaves at least
            a little, a mask is never much larger than its fruit.
        min_views: fewest views of a track sized in 3D (fewer: a fruit seen in one view).
        merge_frac: tracks sharing no view with centres closer than this share of the sum of
            their radii are one fruit.
        min_shared_points: SfM points two instances share for their pair to pass the ray gate and
            for an instance to support a fruit with a looser containment.
        max_view_gap: pairs only from views at most this many apart in the given order (a video's
            keyframes); None: all pairs.
        nominal_diameter_m: the size that places a fruit seen in one view along its ray.
    """

    gate_px: float = 3.0
    gate_radius_frac: float = 0.5
    min_baseline_deg: float = 2.0
    size_ratio: float = 1.8
    diameter_range_m: tuple[float, float] = (0.03, 0.14)
    cluster_frac: float = 0.35
    containment: float = 0.85
    disc_pad: tuple[float, float] = (1.15, 1.5)
    fill_range: tuple[float, float] = (0.08, 1.35)
    min_views: int = 2
    merge_frac: float = 0.5
    min_shared_points: int = 3
    max_view_gap: int | None = 12
    nominal_diameter_m: float = 0.075

    def __post_init__(self) -> None:
        lo, hi = self.diameter_range_m
        if not 0 < lo < hi:
            raise InputError(
                f"AssociateConfig: diameter_range_m needs 0 < min < max, got {(lo, hi)}"
            )
        if self.min_views < 2:
            raise InputError(f"AssociateConfig: min_views must be >= 2, got {self.min_views}")
        if not 0 < self.containment <= 1:
            raise InputError(
                f"AssociateConfig: containment must be in (0, 1], got {self.containment}"
            )
        if self.size_ratio < 1:
            raise InputError(f"AssociateConfig: size_ratio must be >= 1, got {self.size_ratio}")
        if self.max_view_gap is not None and self.max_view_gap < 1:
            raise InputError("AssociateConfig: max_view_gap must be >= 1 or None")


@dataclass(frozen=True)
class FruitTrack:
    """One fruit: its instances across the views.

    Attributes:
        members: ``(view index, instance index)`` pairs, by view, at most one per view.
        center: (3,) float64, initial centre, world frame, metres (a fruit seen in one view: along
            its ray at the nominal size).
        radius: initial radius, metres (one view: the nominal one).
        fragments: further ``(view, instance)`` pieces of this fruit (a leaf across it) in views
            where it has a member; not counted again.
        shared_points: SfM points seen inside two or more of its members' masks.
    """

    members: tuple[tuple[int, int], ...]
    center: np.ndarray
    radius: float
    fragments: tuple[tuple[int, int], ...] = ()
    shared_points: int = 0

    @property
    def n_views(self) -> int:
        """Views in which the fruit has an instance."""
        return len(self.members)

    @property
    def multi_view(self) -> bool:
        """Seen in two views or more (sized in 3D); False: a fruit seen in one view."""
        return len(self.members) >= 2

    @property
    def views(self) -> tuple[int, ...]:
        return tuple(v for v, _ in self.members)


# --- per-instance discs --------------------------------------------------------------------------
@dataclass(frozen=True)
class _Disc:
    view: int
    index: int
    center_px: np.ndarray  # (2,)
    radius_px: float
    area: int
    pixels: np.ndarray  # (P, 2) a sample of the mask's pixels (u, v)
    ray: np.ndarray  # (3,) unit, world
    alpha: float  # angular radius, radians
    points: frozenset


def _discs(views: Sequence[View], point_obs, max_pixels: int = 400) -> list[list[_Disc]]:
    import cv2

    out = []
    for vi, view in enumerate(views):
        intr = view.intrinsics
        R = view.cam_from_world[:, :3]
        f = 0.5 * (intr.fx + intr.fy)
        row = []
        shape = (intr.height, intr.width)
        for k, inst in enumerate(view.instances):
            # the instance's box and a pixel round it: the full frame's cracks and pixels
            window = _window((inst,), shape)
            y0, x0 = window[:2]
            mask = _paste((inst,), window)
            crack = mask_outline(mask) + np.array([x0, y0])
            if len(crack) < 3:
                continue
            (cx, cy), rad = cv2.minEnclosingCircle(crack.astype(np.float32))
            vv, uu = np.nonzero(mask)
            vv, uu = vv + y0, uu + x0
            step = max(1, len(uu) // max_pixels)
            d = np.array([(cx - intr.cx) / intr.fx, (cy - intr.cy) / intr.fy, 1.0])
            ray = R.T @ (d / np.linalg.norm(d))
            pts = frozenset()
            if point_obs is not None:
                pts = frozenset(int(p) for p in np.asarray(point_obs[vi][k]).reshape(-1))
            row.append(
                _Disc(
                    view=vi,
                    index=k,
                    center_px=np.array([cx, cy]),
                    radius_px=float(rad),
                    area=len(uu),
                    pixels=np.stack([uu[::step], vv[::step]], axis=1).astype(float),
                    ray=ray,
                    alpha=float(math.atan(rad / f)),
                    points=pts,
                )
            )
        out.append(row)
    return out


def _check_point_obs(views: Sequence[View], points, point_obs) -> None:
    if point_obs is None:
        return
    if len(point_obs) != len(views):
        raise InputError(
            f"associate: point_obs needs one entry per view ({len(views)}), got {len(point_obs)}"
        )
    n_pts = None if points is None else len(np.asarray(points).reshape(-1, 3))
    for vi, (view, obs) in enumerate(zip(views, point_obs, strict=True)):
        if len(obs) != len(view.instances):
            raise InputError(
                f"associate: point_obs[{vi}] needs one index array per instance of view "
                f"{view.name} ({len(view.instances)}), got {len(obs)}"
            )
        if n_pts is not None:
            for o in obs:
                o = np.asarray(o).reshape(-1)
                if o.size and (o.min() < 0 or o.max() >= n_pts):
                    raise InputError(
                        f"associate: point_obs[{vi}] indexes points outside 0..{n_pts - 1}"
                    )


# --- candidates from pairs -------------------------------------------------------------------------
def _view_pairs(n: int, max_gap: int | None) -> list[tuple[int, int]]:
    gap = n if max_gap is None else max_gap
    return [(i, j) for i in range(n) for j in range(i + 1, min(n, i + gap + 1))]


def _pair_candidates(
    da: list[_Disc],
    db: list[_Disc],
    ea: np.ndarray,
    eb: np.ndarray,
    fa: float,
    fb: float,
    cfg: AssociateConfig,
) -> list[tuple[np.ndarray, float, float, _Disc, _Disc]]:
    """(centre, radius, gate cost, disc a, disc b) of the instance pairs of two views that pass
    the gates."""
    if not da or not db:
        return []
    A = np.array([d.ray for d in da])
    B = np.array([d.ray for d in db])
    b = A @ B.T
    w0 = ea - eb
    dA, dB = A @ w0, B @ w0
    den = np.maximum(1.0 - b * b, 1e-12)
    s = (b * dB[None, :] - dA[:, None]) / den
    t = (dB[None, :] - b * dA[:, None]) / den
    P = ea + s[..., None] * A[:, None, :]
    Q = eb + t[..., None] * B[None, :, :]
    X = 0.5 * (P + Q)
    gap = np.linalg.norm(P - Q, axis=-1)
    alpha_a = np.array([d.alpha for d in da])[:, None]
    alpha_b = np.array([d.alpha for d in db])[None, :]
    rho_a = np.array([d.radius_px for d in da])[:, None]
    rho_b = np.array([d.radius_px for d in db])[None, :]
    gpx_a = fa * 0.5 * gap / np.maximum(s, 1e-9)
    gpx_b = fb * 0.5 * gap / np.maximum(t, 1e-9)
    ok_gate = (gpx_a <= cfg.gate_px + cfg.gate_radius_frac * rho_a) & (
        gpx_b <= cfg.gate_px + cfg.gate_radius_frac * rho_b
    )
    if any(d.points for d in da) and any(d.points for d in db):
        shared = np.array([[len(x.points & y.points) for y in db] for x in da])
        ok_gate |= (shared >= cfg.min_shared_points) & (gpx_a <= 2 * rho_a) & (gpx_b <= 2 * rho_b)
    ra, rb = s * np.sin(alpha_a), t * np.sin(alpha_b)
    lo, hi = (0.5 * v for v in cfg.diameter_range_m)
    r = np.maximum(ra, rb)
    ok = (
        ok_gate
        & (s > 0)
        & (t > 0)
        & (den >= math.sin(math.radians(cfg.min_baseline_deg)) ** 2)
        & (r <= cfg.size_ratio * np.minimum(ra, rb))
        & (r >= lo / 1.3)
        & (r <= hi * 1.3)
    )
    cost = gpx_a / (cfg.gate_px + rho_a) + gpx_b / (cfg.gate_px + rho_b)
    return [
        (X[i, j], float(r[i, j]), float(cost[i, j]), da[i], db[j])
        for i, j in zip(*np.nonzero(ok), strict=True)
    ]


def _hypotheses(cands, cfg: AssociateConfig) -> list[tuple[np.ndarray, float]]:
    """Candidate centres clustered greedily (best gate first): (median centre, upper-quartile
    radius) per cluster, largest clusters first."""
    from scipy.spatial import cKDTree

    if not cands:
        return []
    X = np.array([c[0] for c in cands])
    r = np.array([c[1] for c in cands])
    order = np.argsort([c[2] for c in cands])
    tree = cKDTree(X)
    free = np.ones(len(cands), bool)
    out = []
    for k in order:
        if not free[k]:
            continue
        idx = np.array(tree.query_ball_point(X[k], cfg.cluster_frac * r[k]), dtype=int)
        idx = idx[free[idx]]
        free[idx] = False
        out.append((len(idx), np.median(X[idx], axis=0), float(np.percentile(r[idx], 75))))
    out.sort(key=lambda h: -h[0])
    return [(c, rr) for _, c, rr in out]


# --- support -----------------------------------------------------------------------------------------
def projected_disc(view: View, c: np.ndarray, r: float):
    """Projected centre (u, v), radius (pixels) of the sphere ``(c, r)`` (metres, world frame)
    in ``view``; None when the sphere is not wholly in front of it."""
    pc = view.cam_from_world[:, :3] @ c + view.cam_from_world[:, 3]
    D = float(np.linalg.norm(pc))
    if pc[2] <= r or r >= D:
        return None
    intr = view.intrinsics
    u = intr.fx * pc[0] / pc[2] + intr.cx
    v = intr.fy * pc[1] / pc[2] + intr.cy
    f = 0.5 * (intr.fx + intr.fy)
    return np.array([u, v]), f * math.tan(math.asin(r / D)) * D / pc[2]


def _disc_match(disc: _Disc, uv: np.ndarray, rho: float, cfg: AssociateConfig) -> float:
    """The share of the instance's pixels within the widened projected disc, or 0 when its area
    is implausible for that disc."""
    fill = disc.area / (math.pi * max(rho, 0.5) ** 2)
    if not cfg.fill_range[0] <= fill <= cfg.fill_range[1]:
        return 0.0
    return share_in_disc(disc.pixels, uv, rho, cfg.disc_pad)


def share_in_disc(pixels: np.ndarray, uv: np.ndarray, rho: float, pad) -> float:
    """The share of ``pixels`` ((N, 2) u, v) within the disc of centre ``uv`` (2,) and radius
    ``rho`` pixels widened to ``pad[0] * rho + pad[1]`` (:attr:`AssociateConfig.disc_pad`)."""
    reach = pad[0] * rho + pad[1]
    d2 = np.sum((pixels - uv) ** 2, axis=1)
    return float(np.mean(d2 <= reach * reach))


@dataclass(frozen=True)
class _AllDiscs:
    """Every view's camera and every disc, stacked, for :func:`_support`.

    ``rot`` (V, 3, 3), ``trans`` (V, 3), ``focal`` (V, 4) ``fx, fy, cx, cy``; ``flat`` the
    discs view by view, ``centers`` (N, 2) and ``gates`` (N,) pixels, ``view_of`` (N,)."""

    rot: np.ndarray
    trans: np.ndarray
    focal: np.ndarray
    flat: list
    centers: np.ndarray
    gates: np.ndarray
    view_of: np.ndarray


def _all_discs(views: Sequence[View], discs, cfg: AssociateConfig) -> _AllDiscs:
    flat = [d for row in discs for d in row]
    cams = np.array([v.cam_from_world for v in views])
    focal = np.array(
        [[v.intrinsics.fx, v.intrinsics.fy, v.intrinsics.cx, v.intrinsics.cy] for v in views]
    )
    return _AllDiscs(
        rot=cams[:, :, :3],
        trans=cams[:, :, 3],
        focal=focal.reshape(-1, 4),
        flat=flat,
        centers=np.array([d.center_px for d in flat]).reshape(-1, 2),
        gates=cfg.gate_px + cfg.gate_radius_frac * np.array([d.radius_px for d in flat]),
        view_of=np.array([d.view for d in flat], dtype=int),
    )


def _project_all(alld: _AllDiscs, c: np.ndarray, r: float):
    """:func:`projected_disc` of the sphere ``(c, r)`` in every view at once: (V, 2) centres,
    (V,) radii, (V,) whether the sphere lies wholly in front of the view."""
    pc = np.einsum("vij,j->vi", alld.rot, c) + alld.trans
    D = np.linalg.norm(pc, axis=1)
    ok = (pc[:, 2] > r) & (r < D)
    z = np.where(ok, pc[:, 2], 1.0)
    fx, fy, cx, cy = alld.focal.T
    uv = np.stack([fx * pc[:, 0] / z + cx, fy * pc[:, 1] / z + cy], axis=1)
    with np.errstate(invalid="ignore"):
        rho = 0.5 * (fx + fy) * np.tan(np.arcsin(np.clip(r / D, 0.0, 1.0))) * D / z
    return uv, rho, ok


def _support(
    c,
    r,
    taken: set,
    cfg: AssociateConfig,
    points: frozenset,
    alld: _AllDiscs,
) -> list[tuple[_Disc, float]]:
    """For each view, of the free instances inside the sphere's projected disc, the one whose
    disc centre lies nearest the projected centre (relative to its gate), with ``1 - that``
    (``alld``: the views and discs stacked, :func:`_all_discs`)."""
    if not alld.flat:
        return []
    uv, rho, ok = _project_all(alld, c, r)
    vo = alld.view_of
    offs = np.hypot(alld.centers[:, 0] - uv[vo, 0], alld.centers[:, 1] - uv[vo, 1]) / alld.gates
    best: dict[int, tuple[_Disc, float]] = {}
    for k in np.flatnonzero(ok[vo] & (offs <= 1.0)):
        d, off = alld.flat[k], float(offs[k])
        if (d.view, d.index) in taken or (d.view in best and off >= best[d.view][1]):
            continue
        share = _disc_match(d, uv[d.view], float(rho[d.view]), cfg)
        need = cfg.containment
        if points and len(d.points & points) >= cfg.min_shared_points:
            need = 0.5 * cfg.containment
        if share >= need:
            best[d.view] = (d, off)
    return [(d, 1.0 - off) for _, (d, off) in sorted(best.items())]


def _consistent(members: list[_Disc], views: Sequence[View], cfg: AssociateConfig) -> list[_Disc]:
    """Members whose disc centres lie within the gate of the centre triangulated from all of
    them, the worst dropped one at a time (at least two kept)."""
    members = list(members)
    while len(members) > 2:
        c, _ = _triangulate(members, views)
        errs = []
        for d in members:
            proj = projected_disc(views[d.view], c, 1e-6)
            e = math.inf if proj is None else float(np.hypot(*(proj[0] - d.center_px)))
            errs.append(e / (cfg.gate_px + cfg.gate_radius_frac * d.radius_px))
        k = int(np.argmax(errs))
        if errs[k] <= 1.0:
            break
        del members[k]
    return members


def _triangulate(members: Sequence[_Disc], views: Sequence[View]) -> tuple[np.ndarray, float]:
    """The point nearest the members' disc rays, and the upper-quartile radius they imply."""
    A, b = ray_normal_equations([d.ray for d in members], [views[d.view].eye for d in members])
    c = np.linalg.lstsq(A, b, rcond=None)[0]
    radii = [np.linalg.norm(c - views[d.view].eye) * math.sin(d.alpha) for d in members]
    return c, float(np.percentile(radii, 75))


# --- association ------------------------------------------------------------------------------------
def associate(
    views: Sequence[View],
    config: AssociateConfig | None = None,
    points: np.ndarray | None = None,
    point_obs: Sequence[Sequence[np.ndarray]] | None = None,
) -> tuple[FruitTrack, ...]:
    """Join each fruit's instances across the views: every fruit once.

    Args:
        views: the calibrated keyframes with their instances (a video's in order).
        config: settings; default :class:`AssociateConfig`.
        points: optional (N, 3) sparse SfM points, world frame, metres (only checked against
            ``point_obs``; the association uses which points instances share).
        point_obs: optional, per view, per instance, the indices of the points observed inside
            that instance's mask.

    Returns:
        The fruits: tracks seen in ``min_views`` views or more first (by their first view), then
        the fruits seen in one view (``multi_view`` False). Every instance is in exactly one
        track, as a member or a fragment.

    Raises:
        InputError: fewer than two views, ``point_obs`` not matching the views and instances.
    """
    cfg = config or AssociateConfig()
    views = list(views)
    if len(views) < 2:
        raise InputError(f"associate: {len(views)} view(s) given, at least 2 needed")
    for v in views:
        if not isinstance(v, View):
            raise InputError("associate: views must be pomona.video.associate.View")
    _check_point_obs(views, points, point_obs)
    discs = _discs(views, point_obs)
    cands = []
    for i, j in _view_pairs(len(views), cfg.max_view_gap):
        fi = 0.5 * (views[i].intrinsics.fx + views[i].intrinsics.fy)
        fj = 0.5 * (views[j].intrinsics.fx + views[j].intrinsics.fy)
        cands += _pair_candidates(discs[i], discs[j], views[i].eye, views[j].eye, fi, fj, cfg)
    tracks = _greedy_tracks(views, discs, _hypotheses(cands, cfg), cfg)
    tracks = _merge_tracks(views, tracks, cfg)
    return _finish(views, discs, tracks, cfg)


def _greedy_tracks(views, discs, hyps, cfg: AssociateConfig) -> list[list[_Disc]]:
    """Hypotheses by support: each takes its free instances, is triangulated again from them and
    takes its support again among the free ones."""
    taken: set = set()
    alld = _all_discs(views, discs, cfg)
    scored = []
    for c, r in hyps:
        sup = _support(c, r, taken, cfg, frozenset(), alld)
        if len(sup) >= cfg.min_views:
            scored.append((len(sup), sum(s for _, s in sup), c, r))
    scored.sort(key=lambda h: (-h[0], -h[1]))
    tracks = []
    for _, _, c, r in scored:
        sup = _support(c, r, taken, cfg, frozenset(), alld)
        if len(sup) < cfg.min_views:
            continue
        members = [d for d, _ in sup]
        for _ in range(2):
            c, r = _triangulate(_consistent(members, views, cfg), views)
            pts = frozenset().union(*(d.points for d in members))
            sup = _support(c, r, taken, cfg, pts, alld)
            if len(sup) < cfg.min_views:
                break
            members = [d for d, _ in sup]
        if len(sup) < cfg.min_views:
            continue
        taken.update((d.view, d.index) for d in members)
        tracks.append(members)
    return tracks


def _merge_tracks(views, tracks: list[list[_Disc]], cfg: AssociateConfig) -> list[list[_Disc]]:
    """One fruit seen in two stretches: tracks sharing no view with close centres merge."""
    merged = True
    while merged and len(tracks) > 1:
        merged = False
        geo = [_triangulate(t, views) for t in tracks]
        for a in range(len(tracks)):
            for b in range(a + 1, len(tracks)):
                if {d.view for d in tracks[a]} & {d.view for d in tracks[b]}:
                    continue
                (ca, ra), (cb, rb) = geo[a], geo[b]
                if np.linalg.norm(ca - cb) < cfg.merge_frac * (ra + rb):
                    tracks[a] = sorted(tracks[a] + tracks[b], key=lambda d: d.view)
                    del tracks[b]
                    merged = True
                    break
            if merged:
                break
    return tracks


def _finish(
    views, discs, tracks: list[list[_Disc]], cfg: AssociateConfig
) -> tuple[FruitTrack, ...]:
    """Tracks as :class:`FruitTrack`; leftover instances as fragments or one-view fruits."""
    out = []
    taken = {(d.view, d.index) for t in tracks for d in t}
    geo = [_triangulate(t, views) for t in tracks]
    frags: list[list[tuple[int, int]]] = [[] for _ in tracks]
    singles = []
    for row in discs:
        for d in row:
            if (d.view, d.index) in taken:
                continue
            host = _fragment_host(views, d, tracks, geo, cfg)
            if host is None:
                singles.append(d)
            else:
                frags[host].append((d.view, d.index))
    order = sorted(range(len(tracks)), key=lambda k: (min(d.view for d in tracks[k]), k))
    for k in order:
        members = sorted(tracks[k], key=lambda d: d.view)
        counts: dict[int, int] = {}
        for d in members:
            for p in d.points:
                counts[p] = counts.get(p, 0) + 1
        out.append(
            FruitTrack(
                members=tuple((d.view, d.index) for d in members),
                center=geo[k][0],
                radius=geo[k][1],
                fragments=tuple(sorted(frags[k])),
                shared_points=sum(1 for n in counts.values() if n >= 2),
            )
        )
    r_nom = 0.5 * cfg.nominal_diameter_m
    for d in singles:
        depth = r_nom / math.sin(max(d.alpha, 1e-6))
        out.append(
            FruitTrack(
                members=((d.view, d.index),),
                center=views[d.view].eye + depth * d.ray,
                radius=r_nom,
            )
        )
    return tuple(out)


def _fragment_host(views, d: _Disc, tracks, geo, cfg: AssociateConfig) -> int | None:
    """The track whose disc holds leftover instance ``d`` in a view where it has a member."""
    for k, t in enumerate(tracks):
        if d.view not in {m.view for m in t}:
            continue
        proj = projected_disc(views[d.view], *geo[k])
        if proj is None:
            continue
        reach = cfg.disc_pad[0] * proj[1] + cfg.disc_pad[1]
        share = np.mean(np.sum((d.pixels - proj[0]) ** 2, axis=1) <= reach * reach)
        if share >= cfg.containment:
            return k
    return None


def outline_parts(
    track: FruitTrack, views: Sequence[View], tracks: Sequence[FruitTrack] = ()
) -> list[tuple[int, tuple, tuple]]:
    """Per member of ``track``: its view, its instances (the member and its fragments there) and
    the instances of the other ``tracks`` in that view whose centres lie nearer the camera (its
    occluders): all that :func:`outline_observations` makes its masks of."""
    out = []
    for vi, k in track.members:
        view = views[vi]
        R, t = view.cam_from_world[:, :3], view.cam_from_world[:, 3]
        depth = (R @ track.center + t)[2]
        frags = [view.instances[fk] for fv, fk in track.fragments if fv == vi]
        own = (view.instances[k], *frags)
        occ = tuple(
            view.instances[ok]
            for other in tracks
            if other is not track and (R @ other.center + t)[2] < depth
            for ov, ok in other.members + other.fragments
            if ov == vi
        )
        out.append((vi, own, occ))
    return out


def outline_observations(
    track: FruitTrack,
    views: Sequence[View],
    tracks: Sequence[FruitTrack] = (),
    parts: list[tuple[int, tuple, tuple]] | None = None,
    colors: Mapping[str, ColorPatches] | None = None,
) -> list[OutlineObservation]:
    """A track's views for :func:`pomona.video.outline.fit_outline_sphere`: each member's mask
    (with its fragments), and as occluders the members of the other ``tracks`` in that view whose
    centres lie nearer the camera (``parts``: :func:`outline_parts` of them, made already);
    with ``colors`` (by view name, kept round the view's instances as they were before any cut)
    each view's colour too, the window widened to the patches' pad."""
    out = []
    for vi, own, occluders in parts or outline_parts(track, views, tracks):
        view = views[vi]
        patches = None if colors is None else colors.get(view.name)
        pad = 1 if patches is None else max(patches.pad, 1)
        window = _window(own, (view.intrinsics.height, view.intrinsics.width), pad)
        mask = _paste(own, window)
        occ = _paste(occluders, window)
        color = None if patches is None else patches.window(*window)
        out.append(
            OutlineObservation(
                view.cam_from_world,
                view.intrinsics,
                mask=mask,
                occluder=occ,
                origin=window[:2],
                color=color,
            )
        )
    return out


def _window(instances, shape: tuple[int, int], pad: int = 1) -> tuple[int, int, int, int]:
    """``(y0, x0, y1, x1)``: the instances' boxes and ``pad`` pixels round them, within the
    image."""
    boxes = np.array([inst.box_xyxy for inst in instances])
    x0, y0 = (int(v) - pad for v in boxes[:, :2].min(axis=0))
    x1, y1 = (int(v) + pad for v in boxes[:, 2:].max(axis=0))
    return max(y0, 0), max(x0, 0), min(y1, shape[0]), min(x1, shape[1])


def _paste(instances, window: tuple[int, int, int, int]) -> np.ndarray:
    """The union of the instances' masks within ``window`` (``(y0, x0, y1, x1)``)."""
    y0, x0, y1, x1 = window
    out = np.zeros((y1 - y0, x1 - x0), dtype=bool)
    for inst in instances:
        if isinstance(inst, CropInstance):
            crop, (cy, cx) = inst.crop, inst.origin
        else:
            crop, (cy, cx) = inst.mask, (0, 0)
        ay, ax = max(cy, y0), max(cx, x0)
        by, bx = min(cy + crop.shape[0], y1), min(cx + crop.shape[1], x1)
        if ay < by and ax < bx:
            out[ay - y0 : by - y0, ax - x0 : bx - x0] |= crop[ay - cy : by - cy, ax - cx : bx - cx]
    return out
