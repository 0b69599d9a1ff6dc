"""Instances that hold two fruits, cut along a sized fruit's outline.

A colour segmenter at video resolution often returns two touching fruits as one instance (a
fruit and the crescent of one behind it has no neck to cut at). Once a fruit is sized in 3D its
projected outline in each keyframe is known: the pixels of its instance more than ``pad_px``
outside that outline are not this fruit. :func:`split_by_spheres` cuts them off as instances of
their own (each connected piece of ``min_area_px`` or more), so that a second association can
join them into the hidden fruit's track.

Before any fruit is sized, :func:`split_by_circles` does the same in 2D: an instance's outline is
fitted with the circle most of it lies on (a fruit's rim), and what lies beyond that circle is
cut off only when its own outline is an arc of a second circle (another fruit's rim, not a leaf's
edge or a mask's ragged border).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from pomona._rng import RngLike, as_rng
from pomona.errors import InputError
from pomona.segment2d import Instance
from pomona.video.associate import FruitTrack, View, projected_disc
from pomona.video.crops import CropInstance
from pomona.video.outline import mask_outline

__all__ = [
    "CircleSplitConfig",
    "ResplitConfig",
    "projected_disc",
    "split_by_circles",
    "split_by_spheres",
]


@dataclass(frozen=True)
class ResplitConfig:
    """Settings of :func:`split_by_spheres`.

    Attributes:
        pad_px: pixels of an instance further than this outside its fruit's projected outline
            (the sphere of the fruit's maximum cross-section) belong to another fruit.
        min_area_px: least area of a piece cut off (an instance with only smaller pieces
            beyond the outline is left whole: a mask's ragged edge).
        rounds: cut-and-associate-again rounds at most.
    """

    pad_px: float = 3.0
    min_area_px: int = 40
    rounds: int = 1

    def __post_init__(self) -> None:
        if not self.pad_px >= 0 or self.min_area_px < 1 or self.rounds < 1:
            raise InputError("ResplitConfig: pad_px must be >= 0, min_area_px and rounds >= 1")


def split_by_spheres(
    views: Sequence[View],
    tracks: Sequence[FruitTrack],
    spheres: Sequence[tuple[np.ndarray, float]],
    config: ResplitConfig | None = None,
) -> tuple[list[View], int]:
    """The views with each sized fruit's instances cut to its projected outline.

    Args:
        views: the keyframes as associated.
        tracks: sized fruits' tracks, one per sphere.
        spheres: ``(centre (3,), radius)`` of each, metres, world frame.
        config: settings; default :class:`ResplitConfig`.

    Returns:
        New views (an instance cut keeps its index; the pieces cut off are appended, with its
        score and label) and how many instances were cut.
    """
    cfg = config or ResplitConfig()
    insts = [list(v.instances) for v in views]
    extra: list[list[CropInstance]] = [[] for _ in views]
    n_cut = 0
    for track, (c, r) in zip(tracks, spheres, strict=True):
        for vi, k in track.members:
            proj = projected_disc(views[vi], c, r)
            if proj is None:
                continue
            inst = insts[vi][k]
            crop, (y0, x0), shape = _crop_of(inst, (0, 0))
            beyond = _beyond(crop, proj[0] - (x0, y0), proj[1] + cfg.pad_px)
            if not beyond.any():
                continue
            pieces = _pieces(beyond, cfg.min_area_px)
            kept = crop & ~beyond
            if not pieces or kept.sum() < cfg.min_area_px:
                continue
            made = [
                CropInstance.from_crop(m, (y0, x0), shape, inst.score, inst.label)
                for m in (kept, *pieces)
            ]
            insts[vi][k] = made[0]
            extra[vi] += made[1:]
            n_cut += 1
    out = [
        View(v.name, v.cam_from_world, v.intrinsics, tuple(insts[i] + extra[i]))
        for i, v in enumerate(views)
    ]
    return out, n_cut


def _crop_of(inst, pad: tuple[int, int]):
    """``(window, (y0, x0), (H, W))``: the instance's mask within its box widened by ``pad``
    ``(rows, columns)`` pixels each side (within the image), the window's origin and the image's
    size (a plain :class:`Instance`: its full mask at the origin)."""
    if not isinstance(inst, CropInstance):
        return inst.mask, (0, 0), inst.mask.shape
    (oy, ox), (h, w), (H, W) = inst.origin, inst.crop.shape, inst.shape
    y0, x0 = max(oy - pad[0], 0), max(ox - pad[1], 0)
    y1, x1 = min(oy + h + pad[0], H), min(ox + w + pad[1], W)
    window = np.zeros((y1 - y0, x1 - x0), dtype=bool)
    window[oy - y0 : oy - y0 + h, ox - x0 : ox - x0 + w] = inst.crop
    return window, (y0, x0), (H, W)


def _beyond(mask: np.ndarray, uv: np.ndarray, reach: float) -> np.ndarray:
    """(H, W) bool: the mask's pixels whose centres lie further than ``reach`` from ``uv``."""
    vv, uu = np.nonzero(mask)
    far = (uu - uv[0]) ** 2 + (vv - uv[1]) ** 2 > reach * reach
    out = np.zeros_like(mask)
    out[vv[far], uu[far]] = True
    return out


def _pieces(region: np.ndarray, min_area: int) -> list[np.ndarray]:
    """The 8-connected pieces of ``region`` of ``min_area`` pixels or more."""
    n, lab, stats, _ = cv2.connectedComponentsWithStats(region.astype(np.uint8), connectivity=8)
    return [lab == j for j in range(1, n) if stats[j, cv2.CC_STAT_AREA] >= min_area]


# --- before sizing: a rim circle and the arcs beyond it ------------------------------------------
@dataclass(frozen=True)
class CircleSplitConfig:
    """Settings of :func:`split_by_circles`.

    Attributes:
        tol_px: an outline crack within this many pixels of a circle lies on it.
        min_coverage: least share of a circle's circumference (in 10-degree sectors) its
            cracks cover for it to be a fruit's rim.
        pad_px: mask pixels further than this outside the rim circle are another fruit's.
        min_area_px: least area of a piece cut off.
        piece_rms_px: most RMS distance of a piece's outer outline from the circle fitted to
            it (a second fruit's rim is an arc; a leaf's edge or a ragged border is not).
        piece_coverage: least share of that circle's circumference the piece's outline covers.
        piece_radius: (min, max) of the piece circle's radius over the rim circle's.
        min_radius_px: instances whose enclosing circle is smaller are left whole.
        samples: random crack triples tried for the rim circle.
    """

    tol_px: float = 1.0
    min_coverage: float = 0.5
    pad_px: float = 2.0
    min_area_px: int = 40
    piece_rms_px: float = 1.0
    piece_coverage: float = 0.25
    piece_radius: tuple[float, float] = (0.4, 2.5)
    min_radius_px: float = 6.0
    samples: int = 300

    def __post_init__(self) -> None:
        lo, hi = self.piece_radius
        if not (self.tol_px > 0 and 0 < self.min_coverage <= 1 and 0 < lo < hi):
            raise InputError(
                "CircleSplitConfig: tol_px must be > 0, min_coverage in (0, 1], "
                "0 < piece_radius min < max"
            )
        if self.samples < 1 or self.min_area_px < 1:
            raise InputError("CircleSplitConfig: samples and min_area_px must be >= 1")


def split_by_circles(
    views: Sequence[View], config: CircleSplitConfig | None = None, rng: RngLike = 0
) -> tuple[list[View], int]:
    """The views with each instance that holds a fruit and arcs of others cut: the rim
    circle's pixels (within ``pad_px``) stay the instance, each piece beyond it whose outline is
    another circle's arc becomes an instance of its own (with the same score and label).
    Returns the new views and how many instances were cut."""
    cfg = config or CircleSplitConfig()
    gen = as_rng(rng)
    out, n_cut = [], 0
    for v in views:
        insts: list[Instance | CropInstance] = []
        for inst in v.instances:
            # the box and the 2 pixels round it split_instance crops to: its full-frame parts
            window, origin, shape = _crop_of(inst, (2, 2))
            parts = split_instance(window, cfg, gen)
            n_cut += len(parts) > 1
            if len(parts) == 1:
                insts.append(inst)
            else:
                insts += [
                    CropInstance.from_crop(m, origin, shape, inst.score, inst.label) for m in parts
                ]
        out.append(View(v.name, v.cam_from_world, v.intrinsics, tuple(insts)))
    return out, n_cut


def split_instance(
    mask: np.ndarray, cfg: CircleSplitConfig, rng: np.random.Generator, depth: int = 1
) -> list[np.ndarray]:
    """``mask`` ((H, W) bool) as one mask, or as its rim circle's part first and then the
    pieces beyond it that are arcs of other circles (a piece that is not, split the same way
    again ``depth`` more times: three touching fruits)."""
    vv, uu = np.nonzero(mask)
    if len(uu) < 2 * cfg.min_area_px:
        return [mask]
    y0, x0 = max(vv.min() - 2, 0), max(uu.min() - 2, 0)
    sub = mask[y0 : vv.max() + 3, x0 : uu.max() + 3]
    parts = _split(sub, mask_outline(sub), cfg, rng, depth)
    if len(parts) == 1:
        return [mask]
    out = []
    for m in parts:
        full = np.zeros_like(mask)
        full[y0 : y0 + sub.shape[0], x0 : x0 + sub.shape[1]] = m
        out.append(full)
    return out


def _split(region, cracks, cfg: CircleSplitConfig, rng, depth: int) -> list[np.ndarray]:
    """:func:`split_instance` on a crop: ``region`` a part of the mask, ``cracks`` the whole
    mask's outline (the cuts made inside it are no fruit's rim)."""
    own = cracks[_on(region, cracks)]
    if len(own) < 8:
        return [region]
    (_, _), r_enc = cv2.minEnclosingCircle(own.astype(np.float32))
    rim = None if r_enc < cfg.min_radius_px else _rim_circle(own, r_enc, cfg, rng)
    if rim is None:
        return [region]
    c, r = rim
    pieces = []
    for p in _pieces(_beyond(region, c, r + cfg.pad_px), cfg.min_area_px):
        if _is_rim_piece(p, cracks, r, cfg):
            pieces.append(p)
        elif depth > 0 and len(more := _split(p, cracks, cfg, rng, depth - 1)) > 1:
            pieces += more
    kept = region & ~np.logical_or.reduce(pieces) if pieces else region
    if not pieces or kept.sum() < cfg.min_area_px:
        return [region]
    return [kept, *pieces]


def _on(region: np.ndarray, cracks: np.ndarray) -> np.ndarray:
    """(N,) bool: the cracks with a pixel of ``region`` on one side."""
    h, w = region.shape
    ui = np.clip(np.floor(cracks[:, 0]).astype(int), 0, w - 1)
    vi = np.clip(np.floor(cracks[:, 1]).astype(int), 0, h - 1)
    on = region[vi, ui] | region[np.minimum(vi + 1, h - 1), ui]
    return on | region[vi, np.minimum(ui + 1, w - 1)]


def _circles_through(p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Centres (n, 2) and radii (n,) of the circles through point triples ``p`` (n, 3, 2);
    collinear triples get an infinite radius."""
    a, b, c = p[:, 0], p[:, 1], p[:, 2]
    d = 2 * (a[:, 0] * (b[:, 1] - c[:, 1]) + b[:, 0] * (c[:, 1] - a[:, 1]))
    d += 2 * c[:, 0] * (a[:, 1] - b[:, 1])
    sa, sb, sc = (np.sum(x * x, axis=1) for x in (a, b, c))
    with np.errstate(divide="ignore", invalid="ignore"):
        ux = (sa * (b[:, 1] - c[:, 1]) + sb * (c[:, 1] - a[:, 1]) + sc * (a[:, 1] - b[:, 1])) / d
        uy = (sa * (c[:, 0] - b[:, 0]) + sb * (a[:, 0] - c[:, 0]) + sc * (b[:, 0] - a[:, 0])) / d
    centre = np.stack([ux, uy], axis=1)
    r = np.linalg.norm(a - centre, axis=1)
    r[~np.isfinite(r)] = np.inf
    return centre, r


def _coverage(pts: np.ndarray, c: np.ndarray) -> float:
    """Share of the 36 ten-degree sectors about ``c`` that hold one of ``pts``."""
    ang = np.arctan2(pts[:, 1] - c[1], pts[:, 0] - c[0])
    return len(np.unique(np.floor((ang + np.pi) / (2 * np.pi) * 36).astype(int) % 36)) / 36


def _fit_circle(pts: np.ndarray) -> tuple[np.ndarray, float, float]:
    """Least-squares (algebraic) circle through ``pts``: centre, radius, RMS distance."""
    A = np.column_stack([2 * pts, np.ones(len(pts))])
    b = np.sum(pts * pts, axis=1)
    sol = np.linalg.lstsq(A, b, rcond=None)[0]
    c = sol[:2]
    r = float(np.sqrt(max(sol[2] + c @ c, 0.0)))
    rms = float(np.sqrt(np.mean((np.linalg.norm(pts - c, axis=1) - r) ** 2)))
    return c, r, rms


def _rim_circle(cracks: np.ndarray, r_enc: float, cfg: CircleSplitConfig, rng):
    """The circle most cracks lie on (random triples, then refined on its inliers), within
    the mask's enclosing circle and covering ``min_coverage`` of its circumference; None if
    none does."""
    n = len(cracks)
    idx = rng.integers(0, n, size=(cfg.samples, 3))
    centres, radii = _circles_through(cracks[idx])
    ok = (radii >= cfg.min_radius_px) & (radii <= 1.05 * r_enc)
    if not ok.any():
        return None
    centres, radii = centres[ok], radii[ok]
    dist = np.linalg.norm(cracks[None, :, :] - centres[:, None, :], axis=2)
    inl = np.abs(dist - radii[:, None]) <= cfg.tol_px
    best = int(np.argmax(inl.sum(axis=1)))
    pts = cracks[inl[best]]
    if len(pts) < 3:
        return None
    c, r, _ = _fit_circle(pts)
    pts = cracks[np.abs(np.linalg.norm(cracks - c, axis=1) - r) <= cfg.tol_px]
    if len(pts) < 3 or _coverage(pts, c) < cfg.min_coverage:
        return None
    return c, r


def _is_rim_piece(piece: np.ndarray, cracks: np.ndarray, r_rim: float, cfg) -> bool:
    """Whether the piece's own outline (the mask's cracks on it) is an arc of a fruit-sized
    circle."""
    pts = cracks[_on(piece, cracks)]
    if len(pts) < 8:
        return False
    c, r, rms = _fit_circle(pts)
    lo, hi = cfg.piece_radius
    return (
        rms <= cfg.piece_rms_px
        and lo * r_rim <= r <= hi * r_rim
        and _coverage(pts, c) >= cfg.piece_coverage
    )
