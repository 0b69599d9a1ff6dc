"""A leaf outlined as a fruit, told by its depth: flat where a fruit of its size bulges.

A fruit's visible surface is a cap of a sphere: over the pixels it covers, its depth departs from
the best plane through it by a relief that grows with its radius (about a fifth of the radius for a
fruit seen whole). A leaf, whatever its outline's size, is a thin sheet: its points lie on a plane
within the sensor's noise. :func:`relief` compares the two over the same rays: the points' RMS
distance from their own best plane (measured) against that of the fruit's sphere, as the sizing
placed it, seen along the same rays (expected). :func:`is_flat` calls a detection flat where the
expected relief is well above the noise (so that it can be judged) and the measured relief is a
small share of it. Metres, camera frame.
"""

from __future__ import annotations

import numpy as np

__all__ = ["is_flat", "relief"]


def _plane_rms(points: np.ndarray) -> float:
    """RMS distance of (N, 3) points from their least-squares plane."""
    q = points - points.mean(axis=0)
    return float(np.sqrt(max(np.linalg.eigvalsh(q.T @ q / len(q))[0], 0.0)))


def relief(points: np.ndarray, center: np.ndarray, radius: float) -> tuple[float, float]:
    """(measured, expected) relief, metres: the RMS distance of the (N, 3) camera-frame
    ``points`` from their best plane, and that of the front of the sphere (``center``,
    ``radius``) along the points' rays (a ray that misses the sphere: its closest point)."""
    pts = np.asarray(points, float)
    c = np.asarray(center, float)
    d = pts / np.linalg.norm(pts, axis=1, keepdims=True)
    b = d @ c
    disc = b**2 - (c @ c - radius**2)
    t = b - np.sqrt(np.clip(disc, 0.0, None))
    return _plane_rms(pts), _plane_rms(d * t[:, None])


def is_flat(
    points: np.ndarray,
    center: np.ndarray,
    radius: float,
    noise: float,
    *,
    min_sigmas: float,
    max_share: float,
) -> bool:
    """Whether a detection's ``points`` are too flat for the fruit the sizing made of them
    (``center``, ``radius``): the sphere's expected relief is at least ``min_sigmas`` times the
    depth ``noise`` (metres) and the measured relief is under ``max_share`` of it."""
    if len(points) < 10 or not np.isfinite(radius):
        return False
    measured, expected = relief(points, center, radius)
    return expected >= min_sigmas * noise and measured < max_share * expected
