"""Two touching fruits merged into one track, told apart in 3D from all their outlines at once.

A segmenter at video resolution often returns two touching fruits as one instance in most
keyframes; the track of those instances fits no single sphere (its outline fit is too uncertain
to count, or sized between the two). The outline of two overlapping discs is made of arcs of
each: :func:`fit_outline_pair` fits two spheres jointly to a track's outlines, each crack
explained by the nearer of the two viewing cones (the residual ``min(e1, e2)``, ``e`` the
angular distance from a cone in pixels, positive outside: the signed distance to the union of
the two silhouettes), robustly as :mod:`pomona.video.outline` fits one (cracks far inside are
occlusion edges and drop out, cracks far outside a third fruit's bleed).

A second sphere can only explain cracks *outside* the first: a fruit cut by a leaf (its outline
the rim and the leaf's edge inside it) gains nothing from it, and two discs cannot draw a
straight or concave edge. The pair is accepted only on evidence (:func:`accept_pair`): both
within the diameter range, each the nearer cone of ``min_view_px`` limb cracks in ``min_views``
views or more, the two centres at least ``min_sep`` of the sum of their radii apart (no two
fruits interpenetrate), and the pair's robust cost clearly below one sphere's on the same cracks
(:attr:`PairConfig.min_gain`: an information criterion as :func:`pomona.fit.evidence.bic_gain`,
on the cracks counted once per ``crack_px`` pixels of outline, neighbouring cracks being no
independent evidence).

Starts: the one sphere, and the second fruit where the cracks it leaves outside lie (their
centroid rays triangulated), or either side of it along directions across the mean view.

:func:`split_pairs` then cuts each accepted track's instances between its two fruits (each
pixel to the nearer projected fruit; where both discs hold it, to the one in front) and makes
one track per fruit, which the normal sizing sizes from its own piece's outlines
(:func:`pomona.pipelines.video.pair_fruits`): the pair fit decides the cut, not the sizes.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np

from pomona.errors import FitError, InputError
from pomona.video.associate import FruitTrack, View, outline_observations, projected_disc
from pomona.video.cones import OutlineData, SphereModel, initial_sphere, ray_normal_equations
from pomona.video.crops import CropInstance
from pomona.video.outline import (
    OutlineConfig,
    OutlineObservation,
    levenberg_marquardt,
    limb_coverage,
    limb_sigma,
    limb_weights,
    mask_outline,
    stacked_views,
)

log = logging.getLogger(__name__)

__all__ = [
    "OutlinePair",
    "PairConfig",
    "PairSplit",
    "accept_pair",
    "fit_outline_pair",
    "split_pairs",
]


@dataclass(frozen=True)
class PairConfig:
    """Settings of :func:`fit_outline_pair`, :func:`accept_pair` and :func:`split_pairs`.

    Attributes:
        min_gain: least evidence for two fruits over one: ``n ln(C1 / C2) - 4 ln n`` with ``C1``,
            ``C2`` the one- and two-sphere robust costs (squared residuals over the pair's
            robust sigma, each capped at ``limb_k ** 2``) and ``n`` the cracks over
            ``crack_px``.
        crack_px: cracks per independent observation in the evidence (neighbouring cracks of a
            digitised outline share their error).
        min_views: fewest views in which each fruit is the nearer cone of ``min_view_px`` limb
            cracks.
        min_view_px: fewest limb cracks for a view to support a fruit (and fewest outline
            cracks for a view to be fitted at all, or cracks outside the one sphere for it to
            place the second fruit's start).
        min_sep: least distance of the two centres over the sum of their radii.
        max_sep: most distance of the two centres over the sum of their radii (two fruits
            merged into one mask touch).
        directions: directions across the mean view along which the second fruit is started.
        start_rounds: reweighting rounds of each start before the best is finished.
        rounds: reweighting rounds of the finished fit at most.
        pad_px: in the cut, a pixel within this of a fruit's projected disc is inside it.
        min_area_px: least area of each of the two pieces of an instance cut (else it stays
            whole: the other fruit is hidden or outside that keyframe).
        size_sigma: with a typical diameter given (:func:`fit_outline_pair`'s ``diameter``),
            the sigma of the Gaussian prior on each sphere's log radius about it: a ragged
            merged mask otherwise lets a pair of small spheres take parts of it.
        min_coverage: least :attr:`OutlinePair.coverage` of each fruit (a sphere that explains
            a few cracks of a ragged mask is no fruit's rim).
        min_size_frac: least diameter of each fruit (its outline sphere's times
            ``sphere_bias``) over the typical one, where that is given (a colour segmenter's
            masks that hold a fruit in part split into two small ones).
        sphere_bias: the typical diameter over an outline sphere's (the outline fit's
            ``sphere_bias``: a sphere tangent to an apple's outlines is smaller than its maximum
            cross-section).
    """

    min_gain: float = 10.0
    crack_px: float = 3.0
    min_views: int = 3
    min_view_px: int = 6
    min_sep: float = 0.6
    max_sep: float = 1.3
    directions: int = 6
    start_rounds: int = 3
    rounds: int = 10
    pad_px: float = 1.0
    min_area_px: int = 20
    size_sigma: float = 0.15
    min_coverage: float = 0.2
    min_size_frac: float = 0.75
    sphere_bias: float = 1.07

    def __post_init__(self) -> None:
        if not (0 < self.min_sep < self.max_sep and self.crack_px >= 1):
            raise InputError("PairConfig: need 0 < min_sep < max_sep and crack_px >= 1")
        if min(self.min_views, self.min_view_px, self.directions, self.min_area_px) < 1:
            raise InputError(
                "PairConfig: min_views, min_view_px, directions, min_area_px must be >= 1"
            )
        if self.start_rounds < 1 or self.rounds < 1:
            raise InputError("PairConfig: start_rounds and rounds must be >= 1")
        if not (self.size_sigma > 0 and self.sphere_bias > 0 and self.pad_px >= 0):
            raise InputError("PairConfig: need size_sigma > 0, sphere_bias > 0 and pad_px >= 0")


@dataclass(frozen=True)
class OutlinePair:
    """Two spheres fitted jointly to one track's outlines, and the evidence for them.

    Attributes:
        centers: (2, 3) float64, world frame, metres.
        radii: (2,) float64, metres (the outline spheres', no shape model).
        single: (4,) float64 the one sphere ``(c, r)`` fitted to the same outlines.
        gain: the evidence for two over one (:attr:`PairConfig.min_gain`).
        views: (2,) how many views support each fruit (``min_view_px`` limb cracks).
        sigma_px: the pair's robust residual sigma, pixels.
        coverage: (2,) each fruit's limb cracks over those of its whole projected rim (about
            ``8 rho`` cracks for a disc of ``rho`` pixels), mean over the views.
        accepted: whether :func:`accept_pair` took it.
        reason: why not (empty when accepted).
    """

    centers: np.ndarray
    radii: np.ndarray
    single: np.ndarray
    gain: float
    views: tuple[int, int]
    sigma_px: float
    coverage: tuple[float, float] = (0.0, 0.0)
    accepted: bool = False
    reason: str = ""

    @property
    def separation(self) -> float:
        """Distance of the centres over the sum of the radii."""
        return float(np.linalg.norm(self.centers[0] - self.centers[1]) / self.radii.sum())


# --- outline rays --------------------------------------------------------------------------------
def _rays(obs: OutlineObservation):
    """(N, 3) unit world rays of a view's mask cracks, (N,) pixels per radian, eye (3,), R."""
    R = np.asarray(obs.cam_from_world[:, :3], float)
    t = np.asarray(obs.cam_from_world[:, 3], float)
    px = mask_outline(obs.mask, obs.occluder)
    if obs.origin is not None:
        px = px + np.array([obs.origin[1], obs.origin[0]], float)
    c = obs.intrinsics
    d = np.stack([(px[:, 0] - c.cx) / c.fx, (px[:, 1] - c.cy) / c.fy, np.ones(len(px))], 1)
    n = np.linalg.norm(d, axis=1)
    return (d / n[:, None]) @ R, 0.5 * (c.fx + c.fy) * n, -R.T @ t, R


def outline_data(observations: Sequence[OutlineObservation], min_px: int) -> OutlineData:
    """The views' mask cracks as :class:`~pomona.video.cones.OutlineData` (views with fewer than
    ``min_px`` cracks left out)."""
    views = [_rays(o) for o in observations if o.mask is not None and o.mask.any()]
    views = [v for v in views if len(v[0]) >= min_px]
    if len(views) < 2:
        raise FitError(f"outline pair: only {len(views)} view(s) have {min_px}+ outline pixels")
    return stacked_views(views, None, None)


# --- models --------------------------------------------------------------------------------------
class _Prior:
    """A Gaussian prior on the log radii ``x[idx]`` about ``log radius`` with ``sigma``; none
    when ``radius`` is None."""

    def __init__(self, idx: tuple[int, ...], radius: float | None, sigma: float):
        self.idx, self.sigma = idx, sigma
        self.log_r = None if radius is None else math.log(radius)

    def __call__(self, x: np.ndarray, n: int):
        if self.log_r is None:
            return np.zeros(0), np.zeros((0, n))
        r = np.maximum(x[list(self.idx)], 1e-9)
        J = np.zeros((len(self.idx), n))
        J[np.arange(len(self.idx)), list(self.idx)] = 1.0 / (r * self.sigma)
        return (np.log(r) - self.log_r) / self.sigma, J


class _One:
    """One sphere ``x = (c, r)`` with a radius prior."""

    def __init__(self, sphere: SphereModel, prior: _Prior):
        self.sphere, self.prior = sphere, prior
        self.lower, self.upper, self.x_scale = sphere.lower, sphere.upper, sphere.x_scale

    def outline(self, x: np.ndarray, data: OutlineData, jac: bool = True):
        return self.sphere.outline(x, data, jac)


class _Pair:
    """Two spheres ``x = (c1, r1, c2, r2)``: each crack's residual from the nearer cone."""

    def __init__(self, sphere: SphereModel, prior: _Prior):
        self.sphere, self.prior = sphere, prior
        self.lower = np.concatenate([sphere.lower, sphere.lower])
        self.upper = np.concatenate([sphere.upper, sphere.upper])
        self.x_scale = np.concatenate([sphere.x_scale, sphere.x_scale])

    def outline(self, x: np.ndarray, data: OutlineData, jac: bool = True):
        e1, J1 = self.sphere.outline(x[:4], data, jac)
        e2, J2 = self.sphere.outline(x[4:], data, jac)
        first = e1 <= e2
        e = np.where(first, e1, e2)
        if not jac:
            return e, None
        J = np.zeros((len(e), 8))
        J[first, :4] = J1[first]
        J[~first, 4:] = J2[~first]
        return e, J

    def nearer(self, x: np.ndarray, data: OutlineData) -> np.ndarray:
        """(N,) 0 or 1: which sphere's cone each crack is nearer."""
        e1 = self.sphere.outline(x[:4], data, False)[0]
        e2 = self.sphere.outline(x[4:], data, False)[0]
        return (e2 < e1).astype(int)


def _irls(model, x0, data: OutlineData, cfg: OutlineConfig, start: float, rounds: int):
    """Reweighted least squares with the limb classification annealed from ``start`` pixels;
    returns the solution, the weights and the robust sigma."""
    x = np.clip(x0, model.lower + 1e-9, model.upper - 1e-9)
    w_prev = None
    for it in range(rounds):
        e = model.outline(x, data, False)[0]
        scale = max(start * 0.5**it, cfg.loss_scale_px)
        scale = max(scale, limb_sigma(e, limb_weights(e, scale, cfg)))
        w = limb_weights(e, scale, cfg)
        sw = np.sqrt(w) / scale
        if not np.any(w > 0):
            break
        xn = _damped_gauss_newton(model, data, sw, x)
        step = float(np.abs((xn - x) / model.x_scale).max())
        x = xn
        stable = w_prev is not None and np.array_equal(w > 0, w_prev > 0)
        w_prev = w
        if stable and step < 1e-3 and scale <= cfg.loss_scale_px * 1.0001:
            break
    e = model.outline(x, data, False)[0]
    w = limb_weights(e, cfg.loss_scale_px, cfg)
    sigma = limb_sigma(e, w)
    return x, limb_weights(e, max(cfg.loss_scale_px, sigma), cfg), sigma


def _damped_gauss_newton(model, data: OutlineData, sw: np.ndarray, x, max_iter: int = 20):
    """Minimise ``|sw * e(x)|^2`` by Levenberg-Marquardt steps clipped to the model's bounds."""

    def fun(p, jac):
        e, J = model.outline(p, data, jac)
        ep, Jp = model.prior(p, len(p))
        f = np.concatenate([e * sw, ep])
        return f, (np.vstack([J * sw[:, None], Jp]) if jac else None)

    return levenberg_marquardt(fun, x, model.lower, model.upper, model.x_scale, max_iter)


def _cost(e: np.ndarray, sigma: float, k: float) -> float:
    """Sum of squared residuals over ``sigma``, each capped at ``k ** 2``."""
    return float(np.sum(np.minimum((e / sigma) ** 2, k * k)))


# --- starts --------------------------------------------------------------------------------------
def _across(data: OutlineData, c: np.ndarray, n: int) -> np.ndarray:
    """(n, 3) unit directions across the mean view of ``c``, spread over a half turn."""
    v = c - data.view_eyes.mean(axis=0)
    v /= np.linalg.norm(v)
    a = np.cross(v, [0.0, 0.0, 1.0] if abs(v[2]) < 0.9 else [1.0, 0.0, 0.0])
    a /= np.linalg.norm(a)
    b = np.cross(v, a)
    ang = np.pi * np.arange(n) / n
    return np.cos(ang)[:, None] * a + np.sin(ang)[:, None] * b


def _outside_start(single: np.ndarray, data: OutlineData, cfg: OutlineConfig, sigma, min_px):
    """A second sphere where the cracks the one sphere leaves outside lie: the centroid rays
    of each view's (with ``min_px`` of them or more) triangulated, and the second centre put
    on the line from the one sphere's centre through that point, at least 1.6 of its radius
    away (two touching fruits' centres lie about two radii apart), with its radius; None with
    fewer than two such views."""
    e = SphereModel((1e-6, 1e6), 1.0, 0.0).outline(single, data, False)[0]
    out = e > max(cfg.limb_k * sigma, cfg.outside_px)
    dirs, eyes = [], []
    for i in range(data.n_views):
        k = out & (data.view_of == i)
        if k.sum() >= min_px:
            d = data.rays[k].mean(axis=0)
            dirs.append(d / np.linalg.norm(d))
            eyes.append(data.view_eyes[i])
    if len(dirs) < 2:
        return None
    A, b = ray_normal_equations(dirs, eyes)
    if np.linalg.cond(A) > 1e8:
        return None
    p = np.linalg.solve(A, b)
    c, r = single[:3], single[3]
    step = p - c
    dist = float(np.linalg.norm(step))
    if dist < 1e-9:
        return None
    c2 = c + step / dist * max(dist, 1.6 * r)
    return np.concatenate([single, c2, [r]])


def _starts(single, enclosing, data: OutlineData, cfg: OutlineConfig, pc: PairConfig, sigma):
    """Starting pairs: the outside cracks' fruit beside the one sphere; along each direction,
    the one sphere and another of its size beside it either way, two of 0.6 its radius either
    side of its centre, and two of 0.55 the enclosing cones' sphere's either side of its."""
    c, r = single[:3], single[3]
    out = []
    guided = _outside_start(single, data, cfg, sigma, pc.min_view_px)
    if guided is not None:
        out.append(guided)
    ce, re = enclosing[:3], enclosing[3]
    for d in _across(data, c, pc.directions):
        for s in (1.0, -1.0):
            out.append(np.concatenate([c, [r], c + s * 2.0 * r * d, [r]]))
        out.append(np.concatenate([c - 0.5 * r * d, [0.6 * r], c + 0.5 * r * d, [0.6 * r]]))
        out.append(np.concatenate([ce - 0.5 * re * d, [0.55 * re], ce + 0.5 * re * d, [0.55 * re]]))
    return out


# --- the fit -------------------------------------------------------------------------------------
def fit_outline_pair(
    observations: Sequence[OutlineObservation],
    outline: OutlineConfig | None = None,
    config: PairConfig | None = None,
    diameter: float | None = None,
) -> OutlinePair:
    """Fit one sphere and two spheres to a track's outlines and weigh them
    (:func:`accept_pair`).

    Args:
        observations: one per view (masks with their occluders, as
            :func:`pomona.video.associate.outline_observations` gives them; no colour needed).
        outline: the outline fit's settings (``limb_k``, ``outside_px``, ``bleed_px``,
            ``loss_scale_px``, ``start_scale_px``, ``diameter_range_m``).
        config: settings; default :class:`PairConfig`.
        diameter: metres, the fruits' typical diameter (the run's counted fruits' median): a
            prior on each sphere's (``config.size_sigma``); None: none.

    Returns:
        :class:`OutlinePair`, ``accepted`` or not with its ``reason``.

    Raises:
        InputError: a ``diameter`` that is not a positive number.
        FitError: too few views with an outline, or the views give no baseline.
    """
    cfg, pc = outline or OutlineConfig(), config or PairConfig()
    _check_diameter(diameter)
    data = outline_data(observations, pc.min_view_px)
    sphere = SphereModel(cfg.diameter_range_m, 1.0, 0.0)
    r_prior = None if diameter is None else 0.5 * diameter / pc.sphere_bias
    one = _One(sphere, _Prior((3,), r_prior, pc.size_sigma))
    enclosing = initial_sphere(data)
    single, _, s1 = _irls(one, enclosing, data, cfg, cfg.start_scale_px, pc.rounds)
    pair = _Pair(sphere, _Prior((3, 7), r_prior, pc.size_sigma))
    start = max(s1, cfg.loss_scale_px)
    trials = [
        _irls(pair, x0, data, cfg, start, pc.start_rounds)
        for x0 in _starts(single, enclosing, data, cfg, pc, s1)
    ]
    common = min(t[2] for t in trials)
    costs = [_cost(pair.outline(x, data, False)[0], common, cfg.limb_k) for x, _, _ in trials]
    x, w, sigma = _irls(pair, trials[int(np.argmin(costs))][0], data, cfg, start, pc.rounds)
    e2 = pair.outline(x, data, False)[0]
    e1 = sphere.outline(single, data, False)[0]
    n = len(e2) / pc.crack_px
    c1, c2 = _cost(e1, sigma, cfg.limb_k), _cost(e2, sigma, cfg.limb_k)
    gain = n * math.log(max(c1, 1e-12) / max(c2, 1e-12)) - 4 * math.log(n)
    near = pair.nearer(x, data)
    views, cover = [], []
    for j in (0, 1):
        counts = np.bincount(data.view_of[(w > 0) & (near == j)], minlength=data.n_views)
        views.append(int(np.sum(counts >= pc.min_view_px)))
        cover.append(limb_coverage(counts, x[4 * j : 4 * j + 3], x[4 * j + 3], data))
    found = OutlinePair(
        centers=np.array([x[:3], x[4:7]]),
        radii=np.array([x[3], x[7]]),
        single=single,
        gain=float(gain),
        views=(views[0], views[1]),
        sigma_px=sigma,
        coverage=(cover[0], cover[1]),
    )
    reason = accept_pair(found, cfg, pc, diameter)
    return replace(found, accepted=not reason, reason=reason)


def _check_diameter(diameter: float | None) -> None:
    if diameter is not None and not (math.isfinite(diameter) and diameter > 0):
        raise InputError(
            f"pair fit: the typical diameter must be positive metres or None, got {diameter}"
        )


def accept_pair(
    pair: OutlinePair, outline: OutlineConfig, config: PairConfig, diameter: float | None = None
) -> str:
    """Why ``pair`` is not two fruits ("" when it is): a size out of range (or at its bound) or,
    with the fruits' typical ``diameter`` (metres), under ``config.min_size_frac`` of it; a
    fruit with limb in too few views or too little of its rim; the two too close (one fruit)
    or too far apart; or too little evidence over one sphere."""
    lo, hi = outline.diameter_range_m
    d = 2.0 * pair.radii
    if np.any(d <= lo * 1.001) or np.any(d >= hi * 0.999):
        return f"a diameter out of range ({d[0] * 1e3:.0f}, {d[1] * 1e3:.0f} mm)"
    if diameter is not None and d.min() * config.sphere_bias < config.min_size_frac * diameter:
        return f"a fruit too small for the tree's ({d.min() * 1e3:.0f} mm)"
    if min(pair.views) < config.min_views:
        return f"limb in too few views {pair.views}"
    if min(pair.coverage) < config.min_coverage:
        return f"too little of a rim is limb {pair.coverage}"
    if not config.min_sep <= pair.separation <= config.max_sep:
        return f"separation {pair.separation:.2f} of the radii's sum"
    if not pair.gain >= config.min_gain:
        return f"evidence {pair.gain:.1f} < {config.min_gain}"
    return ""


# --- the cut -------------------------------------------------------------------------------------
@dataclass(frozen=True)
class PairSplit:
    """A track found to hold two fruits, and the two tracks cut from it.

    Attributes:
        pair: the accepted two-sphere fit.
        track: the track as associated.
        fruits: one track per fruit of ``pair`` (its centre and radius the pair's): in each
            keyframe the instance's piece on that fruit, or the whole instance where it holds
            only that one; the track's fragments each to the fruit that holds most of it.
    """

    pair: OutlinePair
    track: FruitTrack
    fruits: tuple[FruitTrack, FruitTrack]


def split_pairs(
    views: Sequence[View],
    tracks: Sequence[FruitTrack],
    candidates: Sequence[FruitTrack],
    outline: OutlineConfig,
    config: PairConfig | None = None,
    diameter: float | None = None,
) -> tuple[list[View], list[PairSplit]]:
    """The views with each candidate track that two fruits explain (:func:`fit_outline_pair`,
    accepted) cut between them: in each of its members, the pixels nearer the second fruit's
    projected disc (or in both discs and the second in front) become an instance of their own,
    appended to the view (the first fruit's keep the instance's index). ``tracks``: all tracks
    (the occluders of each candidate's outlines); ``diameter``: the fruits' typical diameter,
    metres (:func:`fit_outline_pair`; InputError unless positive). Returns the new views and
    the splits, each with its two fruits' tracks."""
    pc = config or PairConfig()
    _check_diameter(diameter)
    insts = [list(v.instances) for v in views]
    splits = []
    for t in candidates:
        try:
            pair = fit_outline_pair(outline_observations(t, views, tracks), outline, pc, diameter)
        except (FitError, InputError) as exc:
            log.debug("track of %d views: no pair fit (%s)", t.n_views, exc)
            continue
        log.debug("track of %d views: pair %s", t.n_views, pair.reason or "accepted")
        if not pair.accepted:
            continue
        fruits = _split_track(t, views, insts, pair, pc)
        splits.append(PairSplit(pair, t, fruits))
    return [replace(v, instances=tuple(insts[i])) for i, v in enumerate(views)], splits


def _split_track(
    t: FruitTrack, views: Sequence[View], insts: list[list], pair: OutlinePair, pc: PairConfig
) -> tuple[FruitTrack, FruitTrack]:
    """The two fruits' tracks of track ``t``: each member cut (:func:`_cut`; the second
    pieces appended to ``insts``, the views' instance lists), and each fragment given whole to
    the fruit that holds most of it (or to the other where that one has no member in its
    view)."""
    members: tuple[list, list] = ([], [])
    for vi, k in t.members:
        made = _cut(views[vi], insts[vi][k], pair, pc)
        if isinstance(made, int):
            members[made].append((vi, k))
        elif made is not None:
            insts[vi][k] = made[0]
            insts[vi].append(made[1])
            members[0].append((vi, k))
            members[1].append((vi, len(insts[vi]) - 1))
    frags: tuple[list, list] = ([], [])
    for vi, k in t.fragments:
        side = _cut(views[vi], insts[vi][k], pair, pc, whole=True)
        has = [any(v == vi for v, _ in m) for m in members]
        if side is not None and (has[side] or has[1 - side]):
            frags[side if has[side] else 1 - side].append((vi, k))
    return tuple(
        FruitTrack(tuple(members[j]), pair.centers[j].copy(), float(pair.radii[j]), tuple(frags[j]))
        for j in (0, 1)
    )


def _cut(view: View, inst, pair: OutlinePair, pc: PairConfig, whole: bool = False):
    """The instance's two pieces (first fruit's, second's); or which fruit (0, 1) holds it
    whole: the other's piece is under ``min_area_px``, or ``whole`` is asked for (the fruit
    with more of its pixels), or the other fruit is not wholly in front of the camera; None
    when neither is."""
    discs = [projected_disc(view, c, r) for c, r in zip(pair.centers, pair.radii, strict=True)]
    if discs[0] is None or discs[1] is None:
        return None if discs[0] is None and discs[1] is None else int(discs[0] is None)
    if isinstance(inst, CropInstance):
        crop, (y0, x0), shape = inst.crop, inst.origin, inst.shape
    else:
        crop, (y0, x0), shape = inst.mask, (0, 0), inst.mask.shape
    vv, uu = np.nonzero(crop)
    gap = [np.hypot(uu + x0 - uv[0], vv + y0 - uv[1]) - rho for uv, rho in discs]
    R, t = view.cam_from_world[:, :3], view.cam_from_world[:, 3]
    front = int(np.argmin([(R @ c + t)[2] for c in pair.centers]))
    inside = [g <= pc.pad_px for g in gap]
    second = np.where(inside[0] & inside[1], front == 1, gap[1] < gap[0])
    n2 = int(second.sum())
    if whole or min(n2, len(second) - n2) < pc.min_area_px:
        return int(n2 > len(second) - n2)
    pieces = []
    for sel in (~second, second):
        m = np.zeros_like(crop)
        m[vv[sel], uu[sel]] = True
        pieces.append(CropInstance.from_crop(m, (y0, x0), shape, inst.score, inst.label))
    return pieces
