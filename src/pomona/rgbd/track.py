"""One fruit seen in several frames of a sequence: registration, tracks and fused sizes.

A camera that moves past a tree (a robot along a row, a hand-held sensor) sees most fruits in
several frames, each from another side and with other leaves in front. The fruits themselves are
the landmarks that register the frames: their centres form a rigid constellation, the distances
between two fruits are the same in every frame that sees both, and no two fruits lie closer
than about a diameter, so that a registered centre is matched without doubt.

* :func:`register_fruits`: the rigid motion between two frames from their fruits' centres and
  diameters alone (no poses, no image features): candidate pairs of similar size, a large set of
  them whose mutual distances agree (greedy cliques of the consistency graph), then the Kabsch
  fit and one-to-one matching by position refined on all fruits.
* :func:`track_fruits`: every frame registered to the ones just before it, matched fruits joined
  into tracks (one fruit per frame at most). Each track's diameter is the inverse-variance mean
  of its views (views more than ``OUTLIER_SIGMAS`` off left out; its uncertainty that of views
  whose errors are partly shared, ``TrackOptions.view_correlation``, and wider where they
  scatter more than they state), its centre the information-weighted mean of the views'
  centres in the group's first frame; each frame's pose, chained from the registrations, is
  fitted again to the fused centres of all its fruits (``POSE_ROUNDS``). The fused values are returned in each frame's own
  camera frame.
* :func:`refind_fruits`: a tracked fruit that a frame's segmenter missed (hidden behind leaves,
  merged into a neighbour's mask) is found again there, where the frame's depth lies on the
  front surface of the track's sphere moved into the frame.

Frames that share too few fruits (other trees, a jump of the camera) are not registered; their
fruits keep their own measurements.

Units: metres; camera frames (OpenCV).
"""

from __future__ import annotations

import numbers
from dataclasses import dataclass, replace

import numpy as np
from scipy.optimize import linear_sum_assignment

from pomona.errors import InputError
from pomona.unionfind import UnionFind

# A view's diameter more than this many standard uncertainties (its own and the others' mean's)
# off the track's weighted mean is left out of it.
OUTLIER_SIGMAS = 3.0
# The views' diameter errors are correlated this much by default (a fruit's shape, its cultivar's
# colour at the mask's edge): :attr:`TrackOptions.view_correlation`.
VIEW_CORRELATION = 0.2
# Candidate pairs (fruits of similar size) the registration weighs at most: the consistency
# graph is quadratic in them (1,000: 8 MB, a few ms).
MAX_CANDIDATES = 1000
# Rounds of fitting each frame's pose to the fused centres of its fruits and fusing them again.
POSE_ROUNDS = 3


@dataclass(frozen=True)
class FrameFruits:
    """The fruits of one frame, as measured there.

    Attributes:
        centers: (n, 3) float centres, this frame's camera frame, metres.
        diameters: (n,) float diameters, metres.
        diameter_std: (n,) float their standard uncertainties, metres (> 0).
        center_std: (n, 3) float standard uncertainties of the centres along the camera's
            x, y, z axes, metres (> 0).
        diameter_shared_std: (n,) float the part of ``diameter_std`` (in quadrature, so at
            most it) whose error is the same in every view of the fruit
            (:attr:`pomona.rgbd.estimate.FruitEstimate.diameter_shared_std`), metres; ``None``:
            none (zeros).
    """

    centers: np.ndarray
    diameters: np.ndarray
    diameter_std: np.ndarray
    center_std: np.ndarray
    diameter_shared_std: np.ndarray | None = None

    def __post_init__(self) -> None:
        c = np.asarray(self.centers, dtype=float).reshape(-1, 3)
        n = len(c)
        shared = self.diameter_shared_std
        fields = {
            "centers": c,
            "diameters": np.asarray(self.diameters, dtype=float).reshape(n),
            "diameter_std": np.asarray(self.diameter_std, dtype=float).reshape(n),
            "center_std": np.asarray(self.center_std, dtype=float).reshape(n, 3),
            "diameter_shared_std": np.zeros(n)
            if shared is None
            else np.asarray(shared, dtype=float).reshape(n),
        }
        for k, v in fields.items():
            if not np.isfinite(v).all():
                raise InputError(f"fruit {k} must be finite")
            object.__setattr__(self, k, v)
        if (fields["diameters"] <= 0).any() or (fields["diameter_std"] <= 0).any():
            raise InputError("fruit diameters and their uncertainties must be positive")
        if (fields["center_std"] <= 0).any():
            raise InputError("fruit centre uncertainties must be positive")
        shared = fields["diameter_shared_std"]
        if (shared < 0).any() or (shared > fields["diameter_std"]).any():
            raise InputError(
                "a fruit's shared diameter uncertainty must be in [0, its diameter_std] (the"
                " part of that std the same in every view)"
            )

    def __len__(self) -> int:
        return len(self.centers)


@dataclass(frozen=True)
class Registration:
    """The rigid motion from frame ``a`` to frame ``b`` found from their fruits.

    Attributes:
        b_from_a: (4, 4) float homogeneous transform, ``x_b = R x_a + t`` (metres).
        pairs: (k, 2) int matched fruits, index in ``a`` and in ``b``.
        rms: RMS distance of the matched centres after the transform, metres.
    """

    b_from_a: np.ndarray
    pairs: np.ndarray
    rms: float


@dataclass(frozen=True)
class TrackOptions:
    """How frames are registered and fruits joined.

    Attributes:
        window: each frame is registered to this many frames before it.
        min_pairs: fewest fruits two frames must share to be registered.
        min_shared: and at least this share of the smaller frame's fruits.
        pair_tolerance: two fruits' distance may differ by this much between frames, metres.
        match_distance: a registered fruit matches one within this distance, metres (fruits'
            centres are about a diameter apart or more).
        size_tolerance: matched fruits' diameters may differ by this much plus three times
            their combined uncertainty, metres.
        max_rms: registrations whose matched centres are further apart than this (RMS) are
            refused, metres.
        refind: find tracked fruits again in frames whose segmenter missed them
            (:func:`refind_fruits`); ``refind_tolerance`` (metres), ``refind_min_frames``,
            ``refind_min_pixels``, ``refind_min_fraction`` and ``refind_max_claimed`` are its
            limits (on the benchmark and the validation set: a tolerance of 10-25 mm, 20-30
            pixels, a fraction of 0.05-0.15 change F1 by under 0.01; at most half the pixels
            held by the frame's fruits rather than 0.3: one merged fruit in a hundred found).
        view_correlation: the correlation of a fruit's views' errors, in [0, 1): a track of n
            views is uncertain by ``(1 + view_correlation (n - 1))`` times the inverse-variance
            mean's variance, in its diameter and its centre: each view's error is taken as a
            part shared by all views (``view_correlation`` of its variance) and a part its own,
            so that n like views never make it surer than ``view_correlation`` times one view's
            variance.
            Views share the errors of what they do not see anew: a fruit's shape and its
            colour at the mask's edge on the simulator's ideal sensor (0-0.3 tried on the
            benchmark and the validation set, colour and true masks: 0.2 puts 93-99 % of the
            fused errors within twice their stated uncertainty, 0: 88-94 %), and on a field
            sensor also the range's bias and the segmenter's edge (:func:`field_tracking`).
    """

    window: int = 5
    min_pairs: int = 5
    min_shared: float = 0.5
    pair_tolerance: float = 0.015
    match_distance: float = 0.025
    size_tolerance: float = 0.005
    max_rms: float = 0.012
    refind: bool = True
    refind_tolerance: float = 0.015
    refind_min_frames: int = 2
    refind_min_pixels: int = 30
    refind_min_fraction: float = 0.1
    refind_max_claimed: float = 0.5
    view_correlation: float = VIEW_CORRELATION

    def __post_init__(self) -> None:
        rho = self.view_correlation
        if isinstance(rho, bool) or not isinstance(rho, numbers.Real) or not 0 <= rho < 1:
            raise InputError(
                f"view_correlation must be a number in [0, 1) (the correlation of a fruit's views'"
                f" errors), got {rho!r}"
            )
        if int(self.window) != self.window or self.window < 1:
            raise InputError(f"window must be a positive whole number, got {self.window!r}")
        if int(self.refind_min_frames) != self.refind_min_frames or self.refind_min_frames < 2:
            raise InputError(
                f"refind_min_frames must be a whole number >= 2 (a track is a fruit seen in two"
                f" frames or more), got {self.refind_min_frames!r}"
            )
        if int(self.min_pairs) != self.min_pairs or self.min_pairs < 3:
            raise InputError(f"min_pairs must be a whole number >= 3, got {self.min_pairs!r}")
        for k in (
            "pair_tolerance",
            "match_distance",
            "size_tolerance",
            "max_rms",
            "refind_tolerance",
        ):
            v = getattr(self, k)
            if not (np.isfinite(v) and v > 0):
                raise InputError(f"{k} must be a positive distance in metres, got {v!r}")
        for k in ("min_shared", "refind_min_fraction", "refind_max_claimed"):
            if not 0 <= getattr(self, k) <= 1:
                raise InputError(f"{k} must be in [0, 1], got {getattr(self, k)!r}")


#: The field profile's view correlation (:func:`field_tracking`). On the field validation sets
#: (benchmarks/DECISIONS.md) the errors over their stated std of one fruit's views correlate by
#: 0.52 (true masks, degraded) and 0.55 (the colour segmenter); at 0.5 the fused errors over
#: their stated std are as large as a frame's (RMS 0.69 / 0.83 fused against 0.68 / 0.86 a
#: frame, true masks; 0.76 / 1.01 against 0.77 / 0.94, the segmenter), at 0.2 20-30 % larger.
FIELD_VIEW_CORRELATION = 0.5
#: The tracking profiles a user picks by name, those of the sizing
#: (:data:`pomona.rgbd.sizing_config.SIZING_PROFILES`).
TRACK_PROFILES = ("ideal", "field")


def field_tracking(base: TrackOptions | None = None) -> TrackOptions:
    """``base`` (default :class:`TrackOptions`) for a field sensor's frames, sized with
    :func:`pomona.rgbd.sizing_config.field_sizing`: the views' errors correlated by
    ``FIELD_VIEW_CORRELATION`` rather than ``VIEW_CORRELATION``. A field sensor's views of
    one fruit share more than the ideal sensor's: the range's systematic error (drawn once a
    sequence), the skin's offset, the segmenter's edge on the same cultivar's colour and the
    fruit's shape at the orientation all frames see it near (benchmarks/DECISIONS.md)."""
    return replace(base or TrackOptions(), view_correlation=FIELD_VIEW_CORRELATION)


def track_profile(name: str, base: TrackOptions | None = None) -> TrackOptions:
    """``base`` (default :class:`TrackOptions`) under the profile ``name`` of
    :data:`TRACK_PROFILES`: ``ideal`` as it is, ``field`` :func:`field_tracking`."""
    if name not in TRACK_PROFILES:
        raise InputError(f"tracking profile {name!r}: not one of {', '.join(TRACK_PROFILES)}")
    base = base or TrackOptions()
    return field_tracking(base) if name == "field" else base


@dataclass(frozen=True)
class FusedFruit:
    """One fruit seen in several frames, fused.

    Attributes:
        center: (3,) float centre in its group's reference frame, metres.
        center_cov: (3, 3) float its covariance, m^2.
        diameter: fused diameter, metres; ``diameter_std`` its standard uncertainty.
        group: the registered group of its frames.
        frames: the frames (indices) that measured it.
        views: the frames its diameter was fused from (outliers left out).
    """

    center: np.ndarray
    center_cov: np.ndarray
    diameter: float
    diameter_std: float
    group: int
    frames: tuple[int, ...]
    views: int


@dataclass(frozen=True)
class Tracks:
    """Fruits of a sequence joined across frames, and their fused measurements.

    Per frame ``k`` (in the order given), arrays over that frame's fruits:

    Attributes:
        track: per frame, (n_k,) int track ids, 0, 1, ... over the whole sequence.
        views: per frame, (n_k,) int frames the fruit's diameter was fused from (1: its own).
        diameter: per frame, (n_k,) float fused diameters, metres.
        diameter_std: per frame, (n_k,) float their standard uncertainties, metres.
        center: per frame, (n_k, 3) float fused centres in that frame's camera frame, metres.
        center_std: per frame, (n_k, 3) float their uncertainties along its x, y, z, metres.
        pose: (K, 4, 4) float each frame's camera-to-reference transform, the reference being
            the first frame of its registered group (identity for a frame registered to no
            earlier one).
        group: (K,) int registered group of each frame (frames of different groups share no
            fruit).
        registrations: ``(a, b, Registration)`` of every pair of frames registered.
        fused: per track seen in two frames or more, :class:`FusedFruit`, by track id.
    """

    track: tuple[np.ndarray, ...]
    views: tuple[np.ndarray, ...]
    diameter: tuple[np.ndarray, ...]
    diameter_std: tuple[np.ndarray, ...]
    center: tuple[np.ndarray, ...]
    center_std: tuple[np.ndarray, ...]
    pose: np.ndarray
    group: np.ndarray
    registrations: tuple[tuple[int, int, Registration], ...]
    fused: dict[int, FusedFruit]

    @property
    def n_tracks(self) -> int:
        """Distinct fruits in the sequence."""
        return int(max((t.max() + 1 for t in self.track if len(t)), default=0))


def rigid_fit(a: np.ndarray, b: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """(4, 4) proper rigid transform (Kabsch) that best maps points ``a`` onto ``b``, least
    squares (weighted by ``weights``, (k,) float, if given); ``a``, ``b``: (k, 3) float, k >= 3
    not all on a line."""
    w = np.ones(len(a)) if weights is None else np.asarray(weights, dtype=float)
    w = w / w.sum()
    ca, cb = w @ a, w @ b
    u, _s, vt = np.linalg.svd((a - ca).T @ ((b - cb) * w[:, None]))
    d = np.sign(np.linalg.det(vt.T @ u.T))
    rot = vt.T @ np.diag([1.0, 1.0, d]) @ u.T
    out = np.eye(4)
    out[:3, :3] = rot
    out[:3, 3] = cb - rot @ ca
    return out


def _apply(t: np.ndarray, x: np.ndarray) -> np.ndarray:
    return x @ t[:3, :3].T + t[:3, 3]


def _size_gate(a: FrameFruits, b: FrameFruits, opts: TrackOptions) -> np.ndarray:
    """(n_a, n_b) bool: the two fruits' diameters agree."""
    dd = np.abs(a.diameters[:, None] - b.diameters[None, :])
    sd = np.hypot(a.diameter_std[:, None], b.diameter_std[None, :])
    return dd <= opts.size_tolerance + 3.0 * sd


def _candidates(a: FrameFruits, b: FrameFruits, gate: np.ndarray) -> np.ndarray:
    """(c, 2) candidate pairs: fruits whose sizes agree, at most ``MAX_CANDIDATES`` (each fruit
    of ``a`` then keeps the fruits of ``b`` closest to it in size)."""
    cand = np.argwhere(gate)
    if len(cand) <= MAX_CANDIDATES:
        return cand
    k = max(3, MAX_CANDIDATES // max(len(a), 1))
    dd = np.where(gate, np.abs(a.diameters[:, None] - b.diameters[None, :]), np.inf)
    nearest = np.argsort(dd, axis=1, kind="stable")[:, :k]
    i = np.repeat(np.arange(len(a)), k)
    j = nearest.ravel()
    keep = gate[i, j]
    return np.column_stack([i[keep], j[keep]])


def _largest_consistent(cand: np.ndarray, a: FrameFruits, b: FrameFruits, tol: float):
    """Indices into ``cand`` ((c, 2) candidate pairs) of a large set whose pairwise distances
    agree within ``tol`` in both frames: greedy cliques of the consistency graph, each grown
    from one of the best connected candidates by adding, best connected first, every candidate
    consistent with all taken so far; the largest kept."""
    da = np.linalg.norm(a.centers[:, None] - a.centers[None], axis=-1)
    db = np.linalg.norm(b.centers[:, None] - b.centers[None], axis=-1)
    i, j = cand[:, 0], cand[:, 1]
    ok = np.abs(da[i[:, None], i[None]] - db[j[:, None], j[None]]) <= tol
    ok &= (i[:, None] != i[None]) & (j[:, None] != j[None])
    degree = ok.sum(axis=1)
    order = np.argsort(-degree, kind="stable")
    best: list[int] = []
    for seed in order[:20]:
        if degree[seed] < len(best):
            break
        clique = [int(seed)]
        alive = ok[seed].copy()
        for c in order:
            if alive[c]:
                clique.append(int(c))
                alive &= ok[c]
                if not alive.any():
                    break
        if len(clique) > len(best):
            best = clique
    return np.array(best, dtype=int)


def register_fruits(
    a: FrameFruits, b: FrameFruits, options: TrackOptions | None = None
) -> Registration | None:
    """The rigid motion from frame ``a`` to frame ``b`` from the fruits both show, or None when
    they share too few (``options.min_pairs``, ``options.min_shared``) to say."""
    opts = options or TrackOptions()
    need = max(opts.min_pairs, int(np.ceil(opts.min_shared * min(len(a), len(b)))))
    if min(len(a), len(b)) < need:
        return None
    gate = _size_gate(a, b, opts)
    cand = _candidates(a, b, gate)
    if len(cand) < need:
        return None
    core = cand[_largest_consistent(cand, a, b, opts.pair_tolerance)]
    if len(core) < 3:
        return None
    pairs = core
    for _ in range(3):
        t = rigid_fit(a.centers[pairs[:, 0]], b.centers[pairs[:, 1]])
        dist = np.linalg.norm(_apply(t, a.centers)[:, None] - b.centers[None], axis=-1)
        cost = np.where(dist <= opts.match_distance, dist, 1e3)
        ia, ib = linear_sum_assignment(cost)
        keep = cost[ia, ib] < 1e3
        new = np.column_stack([ia[keep], ib[keep]])
        if len(new) < 3:
            return None
        if np.array_equal(new, pairs):
            break
        pairs = new
    t = rigid_fit(a.centers[pairs[:, 0]], b.centers[pairs[:, 1]])
    res = np.linalg.norm(_apply(t, a.centers[pairs[:, 0]]) - b.centers[pairs[:, 1]], axis=1)
    rms = float(np.sqrt(np.mean(res**2)))
    if len(pairs) < need or rms > opts.max_rms:
        return None
    return Registration(t, pairs, rms)


class _Joiner:
    """Union-find over (frame, fruit) nodes that never joins two fruits of one frame."""

    def __init__(self, sizes: list[int]) -> None:
        self.offset = np.concatenate([[0], np.cumsum(sizes)]).astype(int)
        self.sets = UnionFind(int(self.offset[-1]))
        self.frames = [{int(k)} for k in np.repeat(np.arange(len(sizes)), sizes)]

    def join(self, fa: int, ia: int, fb: int, ib: int) -> None:
        ra = self.sets.find(self.offset[fa] + ia)
        rb = self.sets.find(self.offset[fb] + ib)
        if ra == rb or self.frames[ra] & self.frames[rb]:
            return
        self.sets.attach(ra, rb)
        self.frames[ra] |= self.frames[rb]

    def labels(self) -> tuple[list[np.ndarray], int]:
        """Each frame's track ids (0, 1, ... in order of first appearance) and their count."""
        _, lab = np.unique(self.sets.roots(), return_inverse=True)
        # Number the tracks in the order they first appear.
        order = np.unique(lab, return_index=True)[1]
        rank = np.empty(len(order), dtype=int)
        rank[np.argsort(order)] = np.arange(len(order))
        lab = rank[lab]
        frames = [lab[self.offset[k] : self.offset[k + 1]] for k in range(len(self.offset) - 1)]
        return frames, len(order)


def _fuse_diameters(
    d: np.ndarray, s: np.ndarray, rho: float, c: np.ndarray | None = None
) -> tuple[float, float, np.ndarray]:
    """(mean, std, used) of one track's view diameters ``d`` with uncertainties ``s``: the
    inverse-variance mean, views beyond ``OUTLIER_SIGMAS`` left out one by one (the worst
    first) while more than two remain. Of each view's std, ``c`` (default none) is an error the
    same in every view (:attr:`FrameFruits.diameter_shared_std`), the rest ``u = sqrt(s^2 -
    c^2)`` its own: the mean's uncertainty is that of the own parts correlated by ``rho``
    (:attr:`TrackOptions.view_correlation`), widened by the Birge ratio where the views scatter
    more than their own parts state, joined in quadrature to the weighted mean of ``c``, which
    no number of views averages away."""
    c = np.zeros(len(d)) if c is None else c
    use = np.ones(len(d), dtype=bool)
    while True:
        w = 1.0 / s[use] ** 2
        mean = float(np.sum(w * d[use]) / np.sum(w))
        var = 1.0 / float(np.sum(w))
        z = np.abs(d - mean) / np.sqrt(s**2 + var)
        z[~use] = -1.0
        worst = int(np.argmax(z))
        if use.sum() <= 2 or z[worst] <= OUTLIER_SIGMAS:
            break
        use[worst] = False
    n = int(use.sum())
    wn = w / np.sum(w)
    u = np.sqrt(np.maximum(s[use] ** 2 - c[use] ** 2, 0.0))
    own = float(np.sum(wn**2 * u**2)) * (1.0 + rho * (n - 1))
    if n > 1:
        chi2 = float(np.sum(((d[use] - mean) / np.maximum(u, 1e-4)) ** 2)) / (n - 1)
        own *= max(1.0, chi2)
    return mean, float(np.sqrt(own + float(wn @ c[use]) ** 2)), use


def _poses(n: int, regs: list[tuple[int, int, Registration]]) -> tuple[np.ndarray, np.ndarray]:
    """Each frame's pose in its group's first frame from the registrations (each frame chained
    to the earlier one it shares most fruits with), and its group."""
    pose = np.tile(np.eye(4), (n, 1, 1))
    group = np.arange(n)
    best: dict[int, tuple[int, int, Registration]] = {}
    for a, b, r in regs:
        if b not in best or len(r.pairs) > len(best[b][2].pairs):
            best[b] = (a, b, r)
    for k in range(n):
        if k in best:
            a, _b, r = best[k]
            # x_ref = pose_a x_a and x_b = T x_a, so pose_b = pose_a T^-1.
            pose[k] = pose[a] @ np.linalg.inv(r.b_from_a)
            group[k] = group[a]
    return pose, group


def _fuse_centre(frames, pose, mem, used, rho: float) -> tuple[np.ndarray, np.ndarray]:
    """(centre, covariance) of one track in its group's reference frame: the information-
    weighted mean of the views ``used`` (each view's centre uncertain along its own camera's
    axes), its covariance that of views correlated by ``rho`` and widened by the Birge ratio
    where they scatter more than they state."""
    info = np.zeros((3, 3))
    vec = np.zeros(3)
    views = []
    for (k, i), u in zip(mem, used, strict=True):
        if not u:
            continue
        rot = pose[k][:3, :3]
        inv = np.linalg.inv(rot @ np.diag(frames[k].center_std[i] ** 2) @ rot.T)
        x = _apply(pose[k], frames[k].centers[i])
        info += inv
        vec += inv @ x
        views.append((x, inv))
    cov = np.linalg.inv(info)
    centre = cov @ vec
    n = len(views)
    cov = cov * (1.0 + rho * (n - 1))
    if n > 1:
        chi2 = sum(float((x - centre) @ inv @ (x - centre)) for x, inv in views) / (3 * (n - 1))
        cov = cov * max(1.0, chi2)
    return centre, cov


def _refine_poses(frames, pose, group, fused, centres) -> np.ndarray:
    """Each frame's pose fitted again to the fused centres of all its tracked fruits (weighted
    by their certainty), rather than chained from one registration; a group's first frame
    stays its reference."""
    out = pose.copy()
    own: dict[int, list[tuple[np.ndarray, np.ndarray, float]]] = {}
    for (mem, used), (c_ref, _cov) in zip(fused, centres, strict=True):
        for (k, i), u in zip(mem, used, strict=True):
            if u:
                w = 1.0 / float(np.sum(frames[k].center_std[i] ** 2))
                own.setdefault(k, []).append((frames[k].centers[i], c_ref, w))
    first = {int(g): int(np.flatnonzero(group == g)[0]) for g in np.unique(group)}
    for k, rows in own.items():
        if k == first[int(group[k])] or len(rows) < 3:
            continue
        a, b, w = (np.array(v) for v in zip(*rows, strict=True))
        out[k] = rigid_fit(a, b, w)
    return out


def track_fruits(frames: list[FrameFruits], options: TrackOptions | None = None) -> Tracks:
    """Join the fruits of a sequence's frames into tracks and fuse each track's views (module
    docstring). ``frames`` in the order they were taken; a frame may have no fruits."""
    opts = options or TrackOptions()
    n = len(frames)
    regs: list[tuple[int, int, Registration]] = []
    for b in range(n):
        for a in range(max(0, b - opts.window), b):
            r = register_fruits(frames[a], frames[b], opts)
            if r is not None:
                regs.append((a, b, r))
    pose, group = _poses(n, regs)
    joiner = _Joiner([len(f) for f in frames])
    # Best registrations first: a conflict (two fruits of one frame) keeps the better match.
    # A registration to a frame of another group (one chained elsewhere) joins nothing: its
    # fruits' centres would be fused in two reference frames.
    for a, b, r in sorted(regs, key=lambda x: (-len(x[2].pairs), x[2].rms)):
        if group[a] != group[b]:
            continue
        for ia, ib in r.pairs:
            joiner.join(a, int(ia), b, int(ib))
    track, n_tracks = joiner.labels()
    members: list[list[tuple[int, int]]] = [[] for _ in range(n_tracks)]
    for k, t in enumerate(track):
        for i, tid in enumerate(t):
            members[tid].append((k, i))

    out_d = [f.diameters.copy() for f in frames]
    out_ds = [f.diameter_std.copy() for f in frames]
    views = [np.ones(len(f), dtype=int) for f in frames]
    fused: list[tuple[list[tuple[int, int]], np.ndarray]] = []  # (views used, ...) per track
    rho = opts.view_correlation
    for mem in members:
        if len(mem) < 2:
            continue
        d = np.array([frames[k].diameters[i] for k, i in mem])
        s = np.array([frames[k].diameter_std[i] for k, i in mem])
        c = np.array([frames[k].diameter_shared_std[i] for k, i in mem])
        mean, std, used = _fuse_diameters(d, s, rho, c)
        for k, i in mem:
            out_d[k][i], out_ds[k][i] = mean, std
            views[k][i] = int(used.sum())
        fused.append((mem, used))
    centres = [_fuse_centre(frames, pose, mem, used, rho) for mem, used in fused]
    for _ in range(POSE_ROUNDS):
        pose = _refine_poses(frames, pose, group, fused, centres)
        centres = [_fuse_centre(frames, pose, mem, used, rho) for mem, used in fused]
    out_c = [f.centers.copy() for f in frames]
    out_cs = [f.center_std.copy() for f in frames]
    for (mem, _used), (c_ref, cov_ref) in zip(fused, centres, strict=True):
        for k, i in mem:
            inv_pose = np.linalg.inv(pose[k])
            out_c[k][i] = _apply(inv_pose, c_ref)
            rot = inv_pose[:3, :3]
            out_cs[k][i] = np.sqrt(np.diag(rot @ cov_ref @ rot.T))
            # Along the camera's axis no surer than the frame itself: the range errors of
            # views from nearby directions share their cause (the mask's edges).
            out_cs[k][i][2] = max(out_cs[k][i][2], frames[k].center_std[i][2])
    by_track = {}
    for (mem, used), (c_ref, cov_ref) in zip(fused, centres, strict=True):
        k0, i0 = mem[0]
        by_track[int(track[k0][i0])] = FusedFruit(
            c_ref,
            cov_ref,
            float(out_d[k0][i0]),
            float(out_ds[k0][i0]),
            int(group[k0]),
            tuple(k for k, _i in mem),
            int(used.sum()),
        )
    return Tracks(
        tuple(track),
        tuple(views),
        tuple(out_d),
        tuple(out_ds),
        tuple(out_c),
        tuple(out_cs),
        pose,
        group,
        tuple(regs),
        by_track,
    )


@dataclass(frozen=True)
class Refound:
    """A tracked fruit found again in a frame whose segmenter missed it.

    Attributes:
        track: its track id.
        center: (3,) float centre in this frame's camera frame, metres; ``center_std`` (3,)
            its uncertainty along the camera's axes.
        diameter: the track's diameter, metres; ``diameter_std`` its uncertainty.
        mask: (H, W) bool the pixels where the depth lies on the fruit's front surface.
        visible_fraction: those pixels' share of the fruit's projected disc.
    """

    track: int
    center: np.ndarray
    center_std: np.ndarray
    diameter: float
    diameter_std: float
    mask: np.ndarray
    visible_fraction: float


def front_surface_mask(
    depth_m: np.ndarray, intrinsics, center: np.ndarray, radius: float, tolerance: float
) -> tuple[np.ndarray, int]:
    """(mask, disc pixels) of a sphere in a frame: ``mask`` (H, W) bool the pixels whose ray
    meets the sphere (centre (3,) camera frame, radius, metres) and whose depth lies within
    ``tolerance`` of its front surface (what of it the camera sees); the disc count is of all
    pixels whose ray meets it."""
    h, w = depth_m.shape
    mask = np.zeros((h, w), dtype=bool)
    c = np.asarray(center, dtype=float)
    if not c[2] > radius:
        return mask, 0
    k = intrinsics
    u, v = k.fx * c[0] / c[2] + k.cx, k.fy * c[1] / c[2] + k.cy
    half = 1.05 * max(k.fx, k.fy) * radius / np.sqrt(c[2] ** 2 - radius**2) + 1
    x0, x1 = max(0, int(u - half)), min(w, int(u + half) + 2)
    y0, y1 = max(0, int(v - half)), min(h, int(v + half) + 2)
    if x0 >= x1 or y0 >= y1:
        return mask, 0
    xs, ys = np.meshgrid(np.arange(x0, x1), np.arange(y0, y1))
    ray = np.stack([(xs - k.cx) / k.fx, (ys - k.cy) / k.fy, np.ones(xs.shape)], axis=-1)
    ray /= np.linalg.norm(ray, axis=-1, keepdims=True)
    b = ray @ c
    disc = b**2 - (c @ c - radius**2)
    inside = disc > 0
    z_front = (b - np.sqrt(np.where(inside, disc, 0.0))) * ray[..., 2]
    z = depth_m[y0:y1, x0:x1]
    with np.errstate(invalid="ignore"):
        mask[y0:y1, x0:x1] = inside & (z > 0) & (np.abs(z - z_front) <= tolerance)
    return mask, int(inside.sum())


def refind_fruits(
    tracks: Tracks,
    frame: int,
    depth_m: np.ndarray,
    intrinsics,
    claimed: np.ndarray,
    options: TrackOptions | None = None,
    depth_noise: float | None = None,
) -> list[Refound]:
    """The tracked fruits that frame ``frame`` should show but its fruits do not hold, found
    in its depth: the track's sphere, moved into the frame by its pose, is visible where the
    measured depth lies on its front surface (within ``options.refind_tolerance`` or three
    times the frame's ``depth_noise``, metres). A fruit is found again when the track has
    ``options.refind_min_frames`` frames or more, and at least ``options.refind_min_pixels``
    pixels and ``options.refind_min_fraction`` of its disc show it, at most
    ``options.refind_max_claimed`` of them held by the frame's fruits (``claimed``, (H, W)
    bool), and it was seen within ``options.window`` frames of this one. Frames registered to
    no other find nothing."""
    opts = options or TrackOptions()
    present = set(int(t) for t in tracks.track[frame])
    tol = max(opts.refind_tolerance, 3.0 * (depth_noise or 0.0))
    inv = np.linalg.inv(tracks.pose[frame])
    out = []
    for tid, f in sorted(tracks.fused.items()):
        if tid in present or f.group != tracks.group[frame]:
            continue
        if len(f.frames) < opts.refind_min_frames:
            continue
        if min(abs(k - frame) for k in f.frames) > opts.window:  # long since out of view
            continue
        c = _apply(inv, f.center)
        mask, n_disc = front_surface_mask(depth_m, intrinsics, c, f.diameter / 2, tol)
        n = int(mask.sum())
        if n < opts.refind_min_pixels or n < opts.refind_min_fraction * n_disc:
            continue
        if np.count_nonzero(mask & claimed) > opts.refind_max_claimed * n:
            continue
        rot = inv[:3, :3]
        std = np.sqrt(np.diag(rot @ f.center_cov @ rot.T))
        out.append(Refound(tid, c, std, f.diameter, f.diameter_std, mask, n / n_disc))
    return out
