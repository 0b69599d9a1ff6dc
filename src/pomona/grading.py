"""EU size classes of apples by maximum cross-section diameter.

The EU marketing standard for apples (Commission Delegated Regulation (EU) 543/2011, Annex I Part B,
as amended by (EU) 2019/428) sets a minimum size of 60 mm diameter for every quality class, and
allows fruit in one package to differ by at most 5 mm (Extra class and Class I, sized by
diameter). Growers and packers therefore count fruit in 5 mm bands from 60 mm; this module does, with each
band count's standard uncertainty from the fruits' own (:func:`grade_std`).
"""

from __future__ import annotations

import math
from collections import Counter
from itertools import pairwise

import numpy as np
from scipy.special import ndtr

EU_MIN_DIAMETER_MM = 60.0
BAND_MM = 5.0
TOP_MM = 90.0


def size_class(diameter_mm: float) -> str:
    """The EU size band of one fruit: ``"<60"``, ``"60-65"``, ..., ``"85-90"``, ``">=90"``."""
    if not math.isfinite(diameter_mm):
        return "unknown"
    if diameter_mm < EU_MIN_DIAMETER_MM:
        return f"<{EU_MIN_DIAMETER_MM:.0f}"
    if diameter_mm >= TOP_MM:
        return f">={TOP_MM:.0f}"
    lo = EU_MIN_DIAMETER_MM + BAND_MM * math.floor((diameter_mm - EU_MIN_DIAMETER_MM) / BAND_MM)
    return f"{lo:.0f}-{lo + BAND_MM:.0f}"


def _band_edges() -> np.ndarray:
    """(B - 1,) the bands' inner edges, mm: 60, 65, ..., 90."""
    return np.arange(EU_MIN_DIAMETER_MM, TOP_MM + BAND_MM / 2, BAND_MM)


def size_classes() -> list[str]:
    """All bands in order, smallest first."""
    e = _band_edges()
    inner = [f"{lo:.0f}-{hi:.0f}" for lo, hi in pairwise(e)]
    return [f"<{EU_MIN_DIAMETER_MM:.0f}", *inner, f">={TOP_MM:.0f}"]


def grade(diameters_mm) -> dict[str, int]:
    """Count of fruits per band (every band present, in order)."""
    counts = Counter(size_class(float(d)) for d in diameters_mm)
    return {band: counts.get(band, 0) for band in size_classes()}


def grade_std(diameters_mm, stds_mm) -> dict[str, float]:
    """Per band (every band, in order, as :func:`grade`) the standard uncertainty of its count:
    ``sqrt(sum_i p_i (1 - p_i))``, ``p_i`` the chance that fruit ``i``'s true diameter lies in
    the band, its error normal with the stated standard uncertainty (``stds_mm``, same length as
    ``diameters_mm``; a fruit with no finite positive std counts as certain). Fruits near a
    band's edges, or sized loosely, make its count uncertain."""
    d = np.asarray(diameters_mm, dtype=float).reshape(-1)
    s = np.asarray(stds_mm, dtype=float).reshape(-1)
    if d.shape != s.shape:
        raise ValueError(f"grade_std: {d.size} diameters but {s.size} stds")
    edges = np.concatenate([[-np.inf], _band_edges(), [np.inf]])
    ok = np.isfinite(s) & (s > 0) & np.isfinite(d)
    cdf = np.empty((d.size, edges.size))
    cdf[ok] = ndtr((edges[None, :] - d[ok, None]) / s[ok, None])
    cdf[~ok] = (edges[None, :] > d[~ok, None]).astype(float)
    p = np.diff(cdf, axis=1)
    var = (p * (1.0 - p)).sum(axis=0)
    return {band: float(np.sqrt(v)) for band, v in zip(size_classes(), var, strict=True)}
