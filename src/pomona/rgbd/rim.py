"""Which outline points are a fruit's rim: a consensus ellipse over arcs of the outline.

A field segmenter's mask takes in a leaf bit beside the fruit (an arc bulging outside its rim) or
misses its shaded side (a straight chord inside it). Least squares, even with a soft loss, pulls
towards such an arc when it holds a fifth of the outline; the rim is found instead as the ellipse
most of the outline agrees with: ellipses through three arcs spread along the ordered outline
(deterministic, every ``stride``-th start), each scored by the points within ``tol_px`` of it,
among those of a fruit's shape (axis ratio, size near the circle through all points). Pixels (or
any units with ``tol`` in them).
"""

from __future__ import annotations

import math

import cv2
import numpy as np

__all__ = ["ellipse_distances", "rim_points"]


def ellipse_distances(pts: np.ndarray, ellipse) -> np.ndarray:
    """(M,) first-order signed distances (negative inside) of (M, 2) points from an OpenCV
    ``RotatedRect`` ellipse ``((cx, cy), (width, height), angle_deg)``."""
    (cx, cy), (w, h), ang = ellipse
    a, b = 0.5 * max(w, 1e-9), 0.5 * max(h, 1e-9)
    t = math.radians(ang)
    ct, st = math.cos(t), math.sin(t)
    dx, dy = pts[:, 0] - cx, pts[:, 1] - cy
    x, y = dx * ct + dy * st, -dx * st + dy * ct
    s = np.sqrt((x / a) ** 2 + (y / b) ** 2)
    grad = np.sqrt((x / a**2) ** 2 + (y / b**2) ** 2) / np.maximum(s, 1e-12)
    return (s - 1.0) / np.maximum(grad, 1e-12)


def rim_points(
    pts: np.ndarray,
    radius: float,
    *,
    tol: float = 1.0,
    min_ratio: float = 0.6,
    arc_fraction: float = 0.1,
    n_starts: int = 24,
    min_share: float = 0.5,
) -> np.ndarray | None:
    """(M,) bool, the points of (M, 2) ordered outline points ``pts`` within ``2 tol`` of the
    ellipse the most of them lie within ``tol`` of; None where no such ellipse holds at least
    ``min_share`` of them (a short or broken outline: nothing to tell the rim by).

    Candidates: ellipses fitted to three arcs of ``arc_fraction`` of the outline each, a third or
    a quarter of it apart, from ``n_starts`` starts; kept where the minor over the major axis is
    at least ``min_ratio`` and the mean half-axis within a factor 1.6 of ``radius`` (the circle
    through all the points)."""
    m = len(pts)
    arc = max(3, round(arc_fraction * m))
    if m < 3 * arc + 3:
        return None
    p32 = np.ascontiguousarray(pts, dtype=np.float32)
    best, best_e = -1, None
    for start in np.linspace(0, m, n_starts, endpoint=False).astype(int):
        for gap in (m // 3, m // 4):
            idx = np.concatenate([(start + k * gap + np.arange(arc)) % m for k in range(3)])
            if len(idx) < 6:
                continue
            ell = cv2.fitEllipseDirect(p32[idx])
            (_c, (w, h), _a) = ell
            if not (np.isfinite(w) and np.isfinite(h) and min(w, h) > 0):
                continue
            if min(w, h) < min_ratio * max(w, h) or not (
                radius / 1.6 < 0.25 * (w + h) < 1.6 * radius
            ):
                continue
            score = int(np.count_nonzero(np.abs(ellipse_distances(pts, ell)) < tol))
            if score > best:
                best, best_e = score, ell
    if best_e is None or best < min_share * m:
        return None
    return np.abs(ellipse_distances(pts, best_e)) < 2.0 * tol
