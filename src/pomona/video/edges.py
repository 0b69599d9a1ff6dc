"""A view's free outline moved onto the keyframe's colour edge before the viewing-cone fit.

A segmenter's mask edge lies off the fruit's limb by half a pixel to a pixel, either way (the
colour segmenter stops short of a shaded limb, a Mask R-CNN grows over the background), and at a
whole tree's scale a pixel is millimetres of diameter. The keyframe's colour shows the limb
itself: each *free* crack of the mask (:func:`pomona.video.outline.mask_outline`: not along the
image border, not against an occluder) is moved along its outward normal onto the colour edge
found within ``search_px`` of it, either side (:func:`pomona.rgbd.edge_search.search_edges`:
L*a*b* profiles, the steepest fall refined to the half-way crossing, sub-pixel). A crack whose
search reaches an occluder (a nearer fruit's mask), the window's edge (the image border, or
colour not kept) stays where the mask put it, as does one with no edge there (too little
contrast: a fruit against a fruit, a cut across the skin).

The normals are those of the mask smoothed over ``normal_sigma_px`` (the cracks' own are
axis-aligned); any point found along a normal lies on the edge, so a normal a little off costs
nothing. Pixels: ``(u, v)`` of the window, centres at integer coordinates.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
from scipy.spatial import cKDTree

from pomona.errors import InputError
from pomona.rgbd.edge_search import search_edges

__all__ = ["EdgeSnapConfig", "crack_normals", "snap_outline"]


@dataclass(frozen=True)
class EdgeSnapConfig:
    """Settings of :func:`snap_outline`.

    Attributes:
        search_px: the colour edge is searched this far (pixels) either side of each crack.
        margin_px: the fruit's and the background's reference colours are taken this much
            beyond the search (pixels; :func:`~pomona.rgbd.edge_search.search_edges`).
        min_contrast: least L*a*b* difference of the two reference colours for an edge.
        normal_sigma_px: Gaussian smoothing (pixels) of the mask whose gradient gives the
            cracks' normals.
        smooth_px: each moved crack moves by the median offset of the moved cracks within this
            (pixels) of it, its own among them: a mask's error along its outline is smooth (a
            shaded limb, a blurred edge), the edge found at each crack is not (skin texture,
            the codec's blocks). ``math.inf``: one offset per view (a dilation or erosion);
            None: each crack its own.
    """

    search_px: float = 2.0
    margin_px: float = 1.0
    min_contrast: float = 12.0
    normal_sigma_px: float = 1.5
    smooth_px: float | None = 3.0

    def __post_init__(self) -> None:
        if not (self.search_px > 0 and self.margin_px > 0 and self.normal_sigma_px > 0):
            raise InputError(
                "EdgeSnapConfig: search_px, margin_px and normal_sigma_px must be > 0, got "
                f"{self.search_px}, {self.margin_px}, {self.normal_sigma_px}"
            )
        if self.smooth_px is not None and not self.smooth_px > 0:
            raise InputError(f"EdgeSnapConfig: smooth_px must be None or > 0, got {self.smooth_px}")
        if not self.min_contrast >= 0:
            raise InputError(f"EdgeSnapConfig: min_contrast must be >= 0, got {self.min_contrast}")

    @property
    def reach_px(self) -> int:
        """Pixels of colour needed round a mask's box: a crack's search, whole pixels and the
        bilinear samples' neighbours (:func:`snap_outline` reads no farther)."""
        return math.ceil(self.search_px + self.margin_px) + 2


def crack_normals(mask: np.ndarray, points: np.ndarray, sigma_px: float = 1.5) -> np.ndarray:
    """(N, 2) unit outward normals at the cracks ``points`` ((N, 2) ``(u, v)``, each half-way
    between a pixel of ``mask`` ((H, W) bool) and a 4-neighbour outside it): minus the gradient
    of the mask smoothed over ``sigma_px``, averaged over the crack's two pixels; the crack's own
    axis where that is flat or points inwards (a one-pixel spur)."""
    m = np.asarray(mask, dtype=np.float32)
    pts = np.asarray(points, dtype=float).reshape(-1, 2)
    if len(pts) == 0:
        return np.zeros((0, 2))
    sm = cv2.GaussianBlur(m, (0, 0), sigma_px, borderType=cv2.BORDER_REPLICATE)
    gy, gx = np.gradient(sm)
    horiz = pts[:, 0] != np.round(pts[:, 0])  # a crack between two pixels of a row
    u0 = np.floor(pts[:, 0]).astype(np.int64)
    v0 = np.floor(pts[:, 1]).astype(np.int64)
    u1, v1 = u0 + horiz, v0 + ~horiz
    g = -0.5 * np.stack([gx[v0, u0] + gx[v1, u1], gy[v0, u0] + gy[v1, u1]], axis=1)
    # the axis from the crack's mask pixel to its outside one
    out_first = ~np.asarray(mask, bool)[v0, u0]
    sign = np.where(out_first, -1.0, 1.0)
    axis = np.stack([np.where(horiz, sign, 0.0), np.where(horiz, 0.0, sign)], axis=1)
    norm = np.linalg.norm(g, axis=1)
    ok = (norm > 1e-6) & (np.sum(g * axis, axis=1) > 0.2 * norm)
    out = axis.copy()
    out[ok] = g[ok] / norm[ok, None]
    return out


def _free_to_search(pts, normals, blocked, reach: int) -> np.ndarray:
    """(N,) bool: the crack's samples at whole pixels ``-reach .. reach`` along its normal all
    lie in the window, and those outside the mask side not in ``blocked`` (H, W)."""
    h, w = blocked.shape
    ok = np.ones(len(pts), dtype=bool)
    for s in range(-reach, reach + 1):
        q = np.rint(pts + s * normals).astype(np.int64)
        inside = (q[:, 0] >= 0) & (q[:, 0] < w) & (q[:, 1] >= 0) & (q[:, 1] < h)
        ok &= inside
        if s > 0:
            qu, qv = np.clip(q[:, 0], 0, w - 1), np.clip(q[:, 1], 0, h - 1)
            ok &= ~blocked[qv, qu]
    return ok


def _smoothed(pts: np.ndarray, off: np.ndarray, radius: float | None) -> np.ndarray:
    """(M,) the median of the offsets ``off`` of the points ``pts`` (M, 2) within ``radius`` of
    each (all of them for an infinite one; ``off`` itself for None)."""
    if radius is None or len(off) < 2:
        return off
    if math.isinf(radius):
        return np.full(len(off), float(np.median(off)))
    near = cKDTree(pts).query_ball_point(pts, radius)
    return np.array([np.median(off[k]) for k in near])


def snap_outline(
    points: np.ndarray,
    mask: np.ndarray,
    color: np.ndarray,
    blocked: np.ndarray | None = None,
    config: EdgeSnapConfig | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """The cracks ``points`` of ``mask`` moved onto the colour edge of ``color``.

    Args:
        points: (N, 2) float64 ``(u, v)`` cracks of ``mask``
            (:func:`pomona.video.outline.mask_outline`).
        mask: (H, W) bool, the fruit's pixels (this window of the image).
        color: (H, W, 3) uint8 RGB of the same window.
        blocked: optional (H, W) bool, pixels a crack's outward search must not reach (the
            occluders; colour not kept).
        config: settings; default :class:`EdgeSnapConfig`.

    Returns:
        points (N, 2) float64 ``(u, v)``, and (N,) bool which of them moved.

    Raises:
        InputError: shapes that do not agree, colour that is not uint8 RGB.
    """
    cfg = config or EdgeSnapConfig()
    m = np.asarray(mask)
    col = np.asarray(color)
    pts = np.asarray(points, dtype=float)
    if m.ndim != 2 or m.dtype != bool:
        raise InputError(f"snap_outline: mask must be (H, W) bool, got {m.shape} {m.dtype}")
    if col.dtype != np.uint8 or col.shape != (*m.shape, 3):
        raise InputError(
            f"snap_outline: color must be {(*m.shape, 3)} uint8 RGB like the mask, "
            f"got {col.shape} {col.dtype}"
        )
    if pts.ndim != 2 or pts.shape[1] != 2 or not np.all(np.isfinite(pts)):
        raise InputError(f"snap_outline: points must be finite (N, 2) (u, v), got {pts.shape}")
    blk = np.zeros(m.shape, bool) if blocked is None else np.asarray(blocked, bool)
    if blk.shape != m.shape:
        raise InputError(f"snap_outline: blocked {blk.shape} and mask {m.shape} differ")
    if len(pts) == 0:
        return pts.copy(), np.zeros(0, bool)
    normals = crack_normals(m, pts, cfg.normal_sigma_px)
    free = _free_to_search(pts, normals, blk, cfg.reach_px - 1)
    out, moved = pts.copy(), np.zeros(len(pts), bool)
    if not free.any():
        return out, moved
    off = search_edges(
        pts[free],
        normals[free],
        col,
        search_px=cfg.search_px,
        margin_px=cfg.margin_px,
        min_contrast=cfg.min_contrast,
    )
    found = ~np.isnan(off)  # no edge found: those cracks stay
    idx = np.flatnonzero(free)[found]
    off = _smoothed(pts[idx], off[found], cfg.smooth_px)
    out[idx] += off[:, None] * normals[idx]
    moved[idx] = True
    return out, moved
