"""The colour edge near a mask's outline, on either side of it.

A field segmenter's mask edge is off the fruit's limb by a pixel or more *either way* (grown over
the background as often as stopped short of it), so the edge is searched within ``search_px`` of
the outline both inwards and outwards (:func:`snap_to_edges` in :mod:`pomona.rgbd.edges` looks only
outwards). Along each outward normal the colour (CIE L*a*b*, bilinear, every quarter pixel) is
projected onto the difference of the fruit's colour ``search_px + margin`` inside and the
background's as far outside; the edge is the steepest fall of that projection (over one pixel),
refined to the half-way crossing between the colours a pixel and a half either side of it
(sub-pixel; exact for a step edge however blurred, as long as the blur is symmetric). Pixels:
(u, v), centres at integer coordinates.
"""

from __future__ import annotations

import math

import numpy as np

from pomona._jit import njit
from pomona.rgbd.edges import lab_inputs, lab_profile

__all__ = ["search_edges"]

_STEP = 0.25  # pixels between samples along a normal
_HALF = 2  # samples in half a pixel
_SIDE = 6  # samples in a pixel and a half


def search_edges(
    points: np.ndarray,
    normals: np.ndarray,
    color: np.ndarray,
    *,
    search_px: float = 4.0,
    margin_px: float = 1.0,
    min_contrast: float = 12.0,
) -> np.ndarray:
    """(M,) offsets in pixels along ``normals`` from contour ``points`` to the colour edge,
    within ``[-search_px, search_px]``; NaN where no edge is found: the colours ``search_px +
    margin_px`` inside and outside differ by under ``min_contrast`` (L*a*b* units), or the
    steepest fall is under a quarter of that difference (a mask cut across the fruit itself).

    Args:
        points: (M, 2) float pixel (u, v) of contour pixels; normals: (M, 2) unit outward.
        color: (H, W, 3) uint8 RGB of the same image.
    """
    reach = float(search_px) + float(margin_px)
    t = np.arange(-reach, reach + 1e-9, _STEP)
    lab, pts, nrm = lab_inputs(color, points, normals)
    return _search(lab, pts, nrm, t, float(search_px), float(min_contrast))


@njit
def _along(prof, j, ref_in, ref_out):
    """The projection of sample ``j`` of ``prof`` onto the colours ``ref_in`` -> ``ref_out``
    (3,): 1 at the inside colour, 0 at the outside one."""
    num = c2 = 0.0
    for c in range(3):
        d = ref_in[c] - ref_out[c]
        num += (prof[j, c] - ref_out[c]) * d
        c2 += d * d
    return num / max(c2, 1e-9)


@njit
def _search(lab, points, normals, t, search_px, min_contrast):
    """The loop of :func:`search_edges` over the (M, 2) points: (M,) offsets, pixels."""
    m, n_t = points.shape[0], len(t)
    prof = np.empty((n_t, 3))
    f = np.empty(n_t)
    out = np.full(m, np.nan)
    half, side = _HALF, _SIDE
    for i in range(m):
        lab_profile(lab, points[i, 0], points[i, 1], normals[i, 0], normals[i, 1], t, prof)
        ref_in, ref_out = prof[0].copy(), prof[-1].copy()
        contrast = 0.0
        for c in range(3):
            contrast += (ref_in[c] - ref_out[c]) ** 2
        if math.sqrt(contrast) < min_contrast:
            continue
        for j in range(n_t):
            f[j] = _along(prof, j, ref_in, ref_out)
        # The steepest fall over one pixel, centred within the search window.
        best, jb = 0.0, -1
        for j in range(half, n_t - half):
            if abs(t[j]) > search_px:
                continue
            drop = f[j - half] - f[j + half]
            if drop > best:
                best, jb = drop, j
        if jb < 0 or best < 0.25:
            continue
        # Refine: the half-way crossing between the colours a pixel and a half either side.
        lo, hi = max(jb - side, 0), min(jb + side, n_t - 1)
        loc_in, loc_out = prof[lo].copy(), prof[hi].copy()
        g_prev = 1.0
        off = t[jb]
        for j in range(lo + 1, hi + 1):
            g = _along(prof, j, loc_in, loc_out)
            if g < 0.5:
                frac = min(max((g_prev - 0.5) / max(g_prev - g, 1e-9), 0.0), 1.0)
                off = t[j - 1] + _STEP * frac
                break
            g_prev = g
        out[i] = off
    return out
