"""The edges of a fruit's mask: which are its own free limb, and where the colour edge lies.

A depth sensor's points at a fruit's edge are its least trustworthy (flying pixels, mask slop, the
grazing angle), but the colour image's outline is sharp. Where an edge of the mask is the fruit's own
limb (background behind it, not a leaf or another fruit in front of it) it bounds the cone of rays
tangent to the fruit. :func:`free_edges` finds those *free* edges; :func:`snap_to_edges` moves
contour points onto the colour edge (a mask that stops short of the limb reads the fruit small).
Pixels: (u, v), centres at integer coordinates.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from pomona._jit import median, njit
from pomona.errors import FitError, InputError

__all__ = [
    "CONTOUR_BIAS_PX",
    "free_edges",
    "free_edges_with_normals",
    "lab_inputs",
    "lab_profile",
    "snap_to_edges",
]


# Contour pixels are the centres of the mask's outermost pixels, which lie on average this far
# (pixels) inside the true outline of a region rasterised at pixel centres (measured on discs of
# 5-60 px radius; see tests/test_silhouette.py).
CONTOUR_BIAS_PX = 0.45


def free_edges(
    mask: np.ndarray,
    depth_m: np.ndarray | None,
    *,
    f_px: float,
    occupied: np.ndarray | None = None,
    probe_px: tuple[int, ...] = (2, 3, 4),
) -> tuple[np.ndarray, np.ndarray]:
    """Contour pixels of ``mask`` and which of them are the fruit's own free limb.

    An edge pixel is *occluded* when the image border cuts it, or when something in front of the
    fruit's limb lies just outside it: a valid depth, probed ``probe_px`` pixels outward, nearer
    than halfway from the fruit's front surface to its limb (front depth plus half the radius, the
    radius taken from the mask's area at the front depth and the focal length ``f_px``). ``occupied``
    (H, W) bool marks pixels of other fruit instances; there the depth rule decides as well.

    Args:
        mask: (H, W) bool, one connected fruit region.
        depth_m: (H, W) float metres (0 or NaN missing), or None (then only the border occludes).

    Returns:
        contour (M, 2) int pixel (u, v), free (M,) bool.
    """
    cnt, free, _normal = free_edges_with_normals(
        mask, depth_m, f_px=f_px, occupied=occupied, probe_px=probe_px
    )
    return cnt, free


def free_edges_with_normals(
    mask: np.ndarray,
    depth_m: np.ndarray | None,
    *,
    f_px: float,
    occupied: np.ndarray | None,
    probe_px: tuple[int, ...],
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`free_edges` and the contour's (M, 2) unit outward normals, which it needs anyway
    (the fit snaps along them)."""
    mask = np.asarray(mask, dtype=bool)
    h, w = mask.shape
    for name, other in (("depth", depth_m), ("occupied", occupied)):
        # (the compiled probe loop reads them at the mask's pixels, unchecked)
        if other is not None and np.shape(other) != mask.shape:
            raise InputError(f"silhouette: {name} {np.shape(other)} and mask {mask.shape} differ")
    contours, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    if not contours:
        raise FitError("silhouette: the mask is empty")
    cnt = max(contours, key=len)[:, 0, :].astype(np.int64)  # (M, 2) u, v
    free = np.ones(len(cnt), dtype=bool)
    normal = _outward_normals(cnt, mask)
    # The image border truncates the fruit.
    at_border = (cnt[:, 0] <= 0) | (cnt[:, 0] >= w - 1) | (cnt[:, 1] <= 0) | (cnt[:, 1] >= h - 1)
    free &= ~at_border
    if depth_m is None:
        return cnt, free, normal
    depth = np.asarray(depth_m, dtype=float)
    inner = cv2.erode(mask.astype(np.uint8), np.ones((3, 3), np.uint8), iterations=2).astype(bool)
    core = inner if np.count_nonzero(inner) >= 5 else mask
    zf = depth[core]
    zf = zf[np.isfinite(zf) & (zf > 0)]
    if len(zf) == 0:
        return cnt, free, normal
    z_front = float(median(zf))
    radius_m = math.sqrt(np.count_nonzero(mask) / math.pi) * z_front / f_px
    limb = z_front + 0.5 * radius_m
    occ = np.zeros((0, 0), np.bool_) if occupied is None else np.asarray(occupied, bool)
    _probe_outside(cnt, normal, mask, depth, occ, limb, np.asarray(probe_px, np.int64), free)
    return cnt, free, normal


@njit
def _probe_outside(cnt, normal, mask, depth, occupied, limb, probes, free):
    """The depth rule of :func:`free_edges`: clears ``free`` (M,) where a probe ``k`` pixels out
    along the normal finds a valid depth nearer than ``limb`` (metres) outside the mask, or
    (with ``occupied`` (H, W), else a (0, 0) array) another fruit's pixel without depth."""
    h, w = mask.shape
    has_occ = occupied.size > 0
    for i in range(cnt.shape[0]):
        for k in probes:
            qu = int(np.rint(cnt[i, 0] + k * normal[i, 0]))
            qv = int(np.rint(cnt[i, 1] + k * normal[i, 1]))
            ok = 0 <= qu < w and 0 <= qv < h
            cu, cv_ = min(max(qu, 0), w - 1), min(max(qv, 0), h - 1)
            zq = depth[cv_, cu]
            has = np.isfinite(zq) and zq > 0
            outside = ok and not mask[cv_, cu]
            if outside and has and zq < limb:
                free[i] = False
            # Another fruit just outside and no depth to tell: occluded if it is not behind.
            if has_occ and outside and occupied[cv_, cu] and not has:
                free[i] = False


@njit
def _outward_normals(cnt: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """(M, 2) unit outward normals of the (M, 2) closed contour ``cnt`` of ``mask`` (from the
    local tangent over +-3 points, robust for non-convex outlines)."""
    h, w = mask.shape
    m = cnt.shape[0]
    nb = 3
    normal = np.empty((m, 2))
    inside = 0
    for i in range(m):
        nx = float(cnt[(i + nb) % m, 1] - cnt[(i - nb) % m, 1])
        ny = -float(cnt[(i + nb) % m, 0] - cnt[(i - nb) % m, 0])
        nrm = math.sqrt(nx * nx + ny * ny)
        if nrm == 0:
            nrm = 1.0
        normal[i, 0], normal[i, 1] = nx / nrm, ny / nrm
        # Orient outward: the point two steps along the normal must be outside the mask.
        tu = int(np.rint(cnt[i, 0] + 2 * normal[i, 0]))
        tv = int(np.rint(cnt[i, 1] + 2 * normal[i, 1]))
        if 0 <= tu < w and 0 <= tv < h and mask[tv, tu]:
            inside += 1
    if inside > 0.5 * m:
        normal = -normal
    return normal


def snap_to_edges(
    points: np.ndarray,
    normals: np.ndarray,
    color: np.ndarray,
    *,
    inside_px: float = 1.0,
    outside_px: float = 3.0,
    min_contrast: float = 12.0,
    min_shift_px: float = 0.5,
) -> np.ndarray:
    """(M,) offsets in pixels along ``normals`` from contour ``points`` to the colour edge.

    A segmenter's outline lies where its threshold was crossed, often a pixel or two inside the
    fruit's real edge (shading darkens the limb). Along each outward normal the colour (CIE
    L*a*b*, bilinear, every quarter pixel) is compared with the fruit's colour ``inside_px``
    inside and the background's ``outside_px`` outside: the edge is where it is first nearer the
    background's than the fruit's (the half-way crossing, sub-pixel by linear interpolation;
    exact for a step edge however blurred, as long as the blur is symmetric). Where fruit and
    background differ by under ``min_contrast`` (L*a*b* units), or no crossing is found, the
    offset is :data:`CONTOUR_BIAS_PX` (the outline of a mask rasterised at pixel centres), and it
    is used unless the edge lies over ``min_shift_px`` beyond it: the snap only corrects a mask
    that stops short.

    Args:
        points: (M, 2) float pixel (u, v) of contour pixels; normals: (M, 2) unit outward.
        color: (H, W, 3) uint8 RGB of the same image.
    """
    t = np.arange(-inside_px, outside_px + 1e-9, 0.25)
    lab, pts, nrm = lab_inputs(color, points, normals)
    return _edge_offsets(lab, pts, nrm, t, float(min_contrast), float(min_shift_px))


def lab_inputs(color: np.ndarray, points: np.ndarray, normals: np.ndarray):
    """``(lab (H, W, 3) float32 CIE L*a*b* of the uint8 RGB ``color``, points (M, 2), normals
    (M, 2))`` as the compiled edge loops take them (contiguous float64 points and normals)."""
    lab = cv2.cvtColor(np.ascontiguousarray(color, dtype=np.uint8), cv2.COLOR_RGB2LAB)
    return (
        lab.astype(np.float32),
        np.ascontiguousarray(points, dtype=float),
        np.ascontiguousarray(normals, dtype=float),
    )


@njit
def lab_profile(lab, x0, y0, nx, ny, t, prof):
    """Fill ``prof`` (T, 3) with bilinear samples of ``lab`` (H, W, 3) at ``(x0, y0) + t (nx,
    ny)`` for the offsets ``t`` (T,) (the nearest pixel beyond the border)."""
    h, w = lab.shape[0], lab.shape[1]
    for j in range(len(t)):
        x, y = x0 + t[j] * nx, y0 + t[j] * ny
        xf, yf = math.floor(x), math.floor(y)
        fx, fy = x - xf, y - yf
        c0, c1 = min(max(xf, 0), w - 1), min(max(xf + 1, 0), w - 1)
        r0, r1 = min(max(yf, 0), h - 1), min(max(yf + 1, 0), h - 1)
        for c in range(3):
            prof[j, c] = (1 - fy) * ((1 - fx) * lab[r0, c0, c] + fx * lab[r0, c1, c]) + fy * (
                (1 - fx) * lab[r1, c0, c] + fx * lab[r1, c1, c]
            )


@njit
def _edge_offsets(lab, points, normals, t, min_contrast, min_shift_px):
    """The loop of :func:`snap_to_edges` over the (M, 2) points: (M,) offsets, pixels. ``lab``
    (H, W, 3) float32 L*a*b*, sampled bilinearly (the nearest pixel beyond the border) at the
    offsets ``t`` (T,) along each normal."""
    m, n_t = points.shape[0], len(t)
    prof = np.empty((n_t, 3))
    out = np.full(m, CONTOUR_BIAS_PX)
    for i in range(m):
        lab_profile(lab, points[i, 0], points[i, 1], normals[i, 0], normals[i, 1], t, prof)
        d0, d1, d2 = prof[0, 0] - prof[-1, 0], prof[0, 1] - prof[-1, 1], prof[0, 2] - prof[-1, 2]
        c2 = d0 * d0 + d1 * d1 + d2 * d2
        if math.sqrt(c2) < min_contrast:
            continue
        c2 = max(c2, 1e-9)
        # f: 1 at the fruit's colour, 0 at the background's; the edge is its first 0.5 crossing.
        f_prev = 1.0
        for j in range(1, n_t):
            f = (
                (prof[j, 0] - prof[-1, 0]) * d0
                + (prof[j, 1] - prof[-1, 1]) * d1
                + (prof[j, 2] - prof[-1, 2]) * d2
            ) / c2
            if f < 0.5:
                frac = min(max((f_prev - 0.5) / max(f_prev - f, 1e-9), 0.0), 1.0)
                off = t[j - 1] + 0.25 * frac
                # Only outwards, and only beyond the rasterised outline's own error.
                if off > CONTOUR_BIAS_PX + min_shift_px:
                    out[i] = off
                break
            f_prev = f
    return out
