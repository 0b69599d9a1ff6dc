"""Two touching fruits in one mask, told apart by their outline: a neck and two rim circles.

A colour segmenter merges two neighbouring fruits of one colour into one mask; where they hang at
the same depth and their surfaces meet, neither OPTICS (no gap in depth) nor the sphere split (a
noisy, blocky time-of-flight cloud bridges them) separates them, and the two are sized as one
large fruit. Their outline still shows them: the mask narrows between two round lobes, and each
lobe's rim is an arc of its own circle. A fruit a leaf or a branch cuts across narrows too, but
its two lobes' rims lie on one circle.

:func:`neck_split` finds the mask's two largest inscribed discs (the peaks of its distance
transform), the neck between them (the highest level at which they fall apart), shares the mask
between them, and fits a circle to each share's rim: the two are two fruits when the neck is
narrow against the smaller lobe, each circle is about its lobe's size, and the circles' centres
lie apart by most of the sum of their radii. Pixels throughout.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from scipy import ndimage

from pomona.rgbd.conic import fit_circle

__all__ = ["NeckSplitConfig", "neck_split"]


@dataclass(frozen=True)
class NeckSplitConfig:
    """Options of :func:`neck_split`.

    Attributes:
        enabled: look for necks at all.
        max_neck: the neck's half-width (the distance transform's saddle between the two lobes)
            is at most this share of the smaller lobe's inscribed radius.
        min_lobe: the smaller lobe's inscribed radius is at least this share of the larger's
            (a leaf bit or a stem is a thin lobe, not a fruit).
        min_lobe_px: and at least this many pixels.
        min_apart: the two rim circles' centres lie at least this share of the sum of their
            radii apart (one fruit cut by a leaf: both arcs on one circle, apart about 0).
        circle_size: each rim circle's radius lies within this factor of its lobe's inscribed
            radius (an arc that fits no round fruit is no evidence).
        rim_margin_px: the rim is the mask's edge within this of its convex hull's edge and
            farther than this from the other lobe (a cut across the fruit is no rim).
    """

    enabled: bool = True
    max_neck: float = 0.7
    min_lobe: float = 0.35
    min_lobe_px: float = 6.0
    min_apart: float = 0.6
    circle_size: float = 1.6
    rim_margin_px: float = 2.0


def _peaks(dt: np.ndarray, least: float) -> tuple[tuple[int, int], tuple[int, int]] | None:
    """The distance transform's highest peak and the highest one outside its inscribed disc
    (pixels (y, x)), or None without a second peak of at least ``least``."""
    y1, x1 = np.unravel_index(int(np.argmax(dt)), dt.shape)
    r1 = dt[y1, x1]
    yy, xx = np.indices(dt.shape)
    outside = np.where((yy - y1) ** 2 + (xx - x1) ** 2 > r1**2, dt, 0.0)
    local = outside >= ndimage.maximum_filter(outside, size=3)
    cand = np.where(local, outside, 0.0)
    y2, x2 = np.unravel_index(int(np.argmax(cand)), cand.shape)
    if cand[y2, x2] < least:
        return None
    return (int(y1), int(x1)), (int(y2), int(x2))


def _saddle(dt: np.ndarray, a: tuple[int, int], b: tuple[int, int]) -> float:
    """The highest level at which ``a`` and ``b`` are apart in ``dt > level`` (the neck's
    half-width), by bisection."""
    lo, hi = 0.0, float(min(dt[a], dt[b]))
    for _ in range(12):
        mid = 0.5 * (lo + hi)
        lab, _n = ndimage.label(dt > mid)
        if lab[a] == lab[b]:
            lo = mid
        else:
            hi = mid
    return lo


def _outer_rim(mask: np.ndarray, margin: float) -> np.ndarray:
    """(h, w) bool: the mask's edge pixels within ``margin`` of its convex hull's edge (a cut
    across the mask, a leaf's or a neck's, lies inside the hull)."""
    pts = cv2.findNonZero(np.ascontiguousarray(mask, np.uint8))
    hull = np.zeros(mask.shape, np.uint8)
    cv2.fillConvexPoly(hull, cv2.convexHull(pts), 1)
    near = ndimage.distance_transform_edt(np.pad(hull, 1))[1:-1, 1:-1] <= margin + 1
    return mask & ~ndimage.binary_erosion(mask, border_value=0) & near


def _rim_circle(rim: np.ndarray, mine: np.ndarray, other: np.ndarray, margin: float):
    """(cx, cy, r) of the circle through ``mine``'s rim pixels away from ``other``, or None."""
    far = ndimage.distance_transform_edt(~other) > margin
    ys, xs = np.nonzero(rim & mine & far)
    if len(xs) < 8:
        return None
    cx, cy, r, _rs, _cs = fit_circle(xs.astype(float), ys.astype(float))
    return (cx, cy, r) if np.isfinite(r) and r > 0 else None


def neck_split(mask: np.ndarray, cfg: NeckSplitConfig | None = None) -> list[np.ndarray]:
    """``mask`` ((h, w) bool) as the one or two fruits it shows: two (h, w) bool masks when it is
    two touching round lobes (module docstring), else ``[mask]``."""
    cfg = cfg or NeckSplitConfig()
    if not cfg.enabled or np.count_nonzero(mask) < 20:
        return [mask]
    ys, xs = np.nonzero(mask)
    pad = int(np.ceil(cfg.rim_margin_px)) + 3
    y0, x0 = max(int(ys.min()) - pad, 0), max(int(xs.min()) - pad, 0)
    y1 = min(int(ys.max()) + pad + 1, mask.shape[0])
    x1 = min(int(xs.max()) + pad + 1, mask.shape[1])
    parts = _split_window(mask[y0:y1, x0:x1], cfg)
    if len(parts) == 1:
        return [mask]
    out = []
    for p in parts:
        full = np.zeros_like(mask)
        full[y0:y1, x0:x1] = p
        out.append(full)
    return out


def _split_window(mask: np.ndarray, cfg: NeckSplitConfig) -> list[np.ndarray]:
    """:func:`neck_split` on the window of the image around the mask (the same masks, in it)."""
    m8 = np.ascontiguousarray(mask, np.uint8)
    dt = cv2.distanceTransform(np.pad(m8, 1), cv2.DIST_L2, 5)[1:-1, 1:-1]
    least = max(cfg.min_lobe_px, cfg.min_lobe * float(dt.max()))
    peaks = _peaks(dt, least)
    if peaks is None:
        return [mask]
    a, b = peaks
    ra, rb = float(dt[a]), float(dt[b])
    if _saddle(dt, a, b) > cfg.max_neck * rb:
        return [mask]
    # Each pixel to the lobe whose inscribed disc it is nearer, in radii.
    yy, xx = np.indices(mask.shape)
    da = np.hypot(yy - a[0], xx - a[1]) / ra
    db = np.hypot(yy - b[0], xx - b[1]) / rb
    parts = [mask & (da <= db), mask & (db < da)]
    rim = _outer_rim(mask, cfg.rim_margin_px)
    circles = [_rim_circle(rim, p, q, cfg.rim_margin_px) for p, q in (parts, parts[::-1])]
    if any(c is None for c in circles):
        return [mask]
    for (_cx, _cy, r), lobe in zip(circles, (ra, rb), strict=True):
        if not lobe / cfg.circle_size <= r <= lobe * cfg.circle_size:
            return [mask]
    (xa, ya, r1), (xb, yb, r2) = circles
    if np.hypot(xa - xb, ya - yb) < cfg.min_apart * (r1 + r2):
        return [mask]
    return parts
