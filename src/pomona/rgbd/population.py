"""The population step: each fruit's size combined with the frame's size distribution, and the
disagreement of its readings added to what is stated.

Fruits of one tree vary in size by about 10 % (coefficient of variation); a fruit seen as a sliver
behind leaves is sized by its few points to within a centimetre at best. The frame's well
measured fruits make a prior for the others (:func:`shrink_to_population`); what two readings of
one fruit disagree by says how far either may be off (:func:`state_disagreement`). Metres.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from pomona.records import size_confidence
from pomona.rgbd.estimate import FruitEstimate
from pomona.rgbd.outline import tall_doubt
from pomona.rgbd.sizing_config import SizingConfig
from pomona.stats import column_medians, robust_sigma_about

__all__ = [
    "shrink_to_population",
    "size_distribution",
    "state_disagreement",
    "state_mask_edge",
    "state_tall_doubt",
    "well_measured",
]


def size_distribution(d: np.ndarray, cfg: SizingConfig) -> tuple[float, float]:
    """(centre, spread) of well measured diameters ``d`` (metres): their median, and the
    standard deviation of those within ``cfg.population_trim`` robust sigmas of it, at least
    ``cfg.population_min_sd``."""
    med = float(np.median(d))
    mad = float(robust_sigma_about(d, med))
    kept = d[np.abs(d - med) <= cfg.population_trim * max(mad, 1e-4)]
    sd = float(np.std(kept, ddof=1)) if len(kept) > 1 else mad
    return med, max(sd, cfg.population_min_sd)


def well_measured(estimates: list[FruitEstimate], cfg: SizingConfig) -> list[float]:
    """The diameters (metres) of the well measured ``estimates``, which make the frame's size
    distribution: those measured better than ``cfg.population_good``; where fewer than
    ``cfg.population_min`` are, the ``population_min`` best of those measured better than
    ``cfg.population_fallback`` (where that is set), so that a frame short of one fruit under
    the bound still has the prior."""
    good = [e.diameter for e in estimates if e.diameter_std < cfg.population_good]
    if len(good) >= cfg.population_min or cfg.population_fallback <= 0:
        return good
    best = sorted(
        (e for e in estimates if e.diameter_std < cfg.population_fallback),
        key=lambda e: e.diameter_std,
    )
    return [e.diameter for e in best[: cfg.population_min]]


def shrink_to_population(
    estimates: list[FruitEstimate],
    config: SizingConfig | None = None,
    points: list[np.ndarray] | None = None,
) -> list[FruitEstimate]:
    """Combine each estimate with the size distribution of the frame's well measured fruits.

    Fruits of one tree vary in size by about 10 % (coefficient of variation); a fruit seen as a
    sliver behind leaves is sized by its few points to within a centimetre at best. Where at least
    ``population_min`` fruits are measured to better than ``population_good`` (or
    ``population_fallback``: :func:`well_measured`), their median and
    spread (:func:`size_distribution`, at least 4 mm) make a Gaussian prior on the diameter, and
    every estimate is replaced by its product with it (the precision-weighted mean; an estimate
    better than the spread that would move by under a quarter of its own standard error is kept as
    it is). The sphere is scaled about the middle of the fruit's seen surface (the median of
    its ``points``, (N, 3) each), which so stays on it; without points the centre moves along
    its viewing ray, keeping the front surface; a ``depth_free`` estimate scales about the camera
    (its outline stays put). Estimates that moved get ``+prior`` in their ``method``.

    Returns the estimates in the same order.
    """
    cfg = config or SizingConfig()
    good = well_measured(estimates, cfg)
    if not cfg.population_prior or len(good) < cfg.population_min:
        return list(estimates)
    mu, sd = size_distribution(np.asarray(good, float), cfg)
    out = []
    for k, e in enumerate(estimates):
        w_e = 1.0 / max(e.diameter_std, 1e-6) ** 2
        w_p = 1.0 / sd**2
        d = (w_e * e.diameter + w_p * mu) / (w_e + w_p)
        if e.diameter_std <= sd and abs(d - e.diameter) < 0.25 * e.diameter_std:
            # A good measurement that would move well within its own error: keep it.
            out.append(e)
            continue
        if e.depth_free:
            # Placed by its outline: the same outline on a larger fruit is farther.
            center = e.center * (d / e.diameter)
        elif points is not None and len(points[k]):
            # Scale the sphere about the middle of the seen surface, which stays on it.
            anchor = column_medians(points[k])
            center = anchor + (e.center - anchor) * (d / e.diameter)
        else:
            ray = e.center / max(float(np.linalg.norm(e.center)), 1e-9)
            center = e.center + 0.5 * (d - e.diameter) * ray
        d_std = 1.0 / math.sqrt(w_e + w_p)
        out.append(
            replace(
                e,
                center=center,
                diameter=float(d),
                diameter_std=float(d_std),
                center_std=np.hypot(e.center_std, 0.5 * d_std),
                confidence=size_confidence(d_std, d),
                method=e.method + "+prior",
            )
        )
    return out


def state_disagreement(
    estimates: list[FruitEstimate], config: SizingConfig | None = None
) -> list[FruitEstimate]:
    """Each estimate with the disagreement of its readings added to its stated uncertainty.

    Where the final diameter and the fruit's own 3D sphere differ by ``delta``,
    ``config.disagreement * delta`` joins ``diameter_std`` in quadrature (and the confidence follows): two readings of
    one fruit that differ say how far either may be off, which the fits' own statistics cannot
    (a colour mask that stops short of the fruit or runs onto a neighbour). With
    ``config.disagreement_visible``, only for fruit seen less than that share: on field depth
    the sphere of a well seen fruit is the worse witness, and the gap states its error. Applied after
    :func:`shrink_to_population`, so that it changes what is stated, not what is measured; set so
    that errors over stated uncertainties have about unit RMS through the colour segmenter on
    synthetic sets (``benchmarks/bench_rgbd.py``).
    """
    cfg = config or SizingConfig()
    below = cfg.disagreement_visible
    return [
        e
        if e.sphere is None or (below is not None and e.visible_fraction >= below)
        else _stated(e, cfg.disagreement * abs(2.0 * float(e.sphere.radius) - e.diameter))
        for e in estimates
    ]


def state_mask_edge(
    estimates: list[FruitEstimate], fx: float, config: SizingConfig | None = None
) -> list[FruitEstimate]:
    """Each estimate with the mask-edge error joined to its stated uncertainty: ``2
    config.mask_edge_px z / fx`` in quadrature, ``z`` the fruit's distance (metres) and ``fx`` the
    colour camera's focal length (pixels). A mask whose edge is off the limb by ``d`` pixels all
    round reads an outline's diameter off by ``2 d z / fx``; the offset is common to the outline,
    so its pixels' number does not average it away. A sphere's size hangs on the mask too (the
    points it lets in, the cap it cuts), and stating the term for outline-based sizes alone would
    weigh a fruit's sphere-sized views above its outline-sized ones when a track fuses them. Applied
    last, so that it changes what is stated, not what is measured."""
    cfg = config or SizingConfig()
    if cfg.mask_edge_px <= 0:
        return list(estimates)
    return [
        _stated(e, 2.0 * cfg.mask_edge_px * float(np.linalg.norm(e.center)) / fx) for e in estimates
    ]


def state_tall_doubt(
    estimates: list[FruitEstimate], fx: float, config: SizingConfig | None = None
) -> list[FruitEstimate]:
    """Each outline-sized estimate with the doubt of its largest width joined to its stated
    uncertainty (``config.tall_doubt`` with ``largest_width``): the reading's RMS error between
    a tall fruit, whose equator is the outline's minor axis, and a flat one, whose equator is
    its major (:func:`pomona.rgbd.outline.tall_doubt`, ``fx`` the colour camera's focal length,
    pixels). Every view of a tall fruit seen from the side reads its height alike, so the term
    is also the estimate's ``diameter_shared_std``, which a track does not average away.
    Applied after :func:`shrink_to_population`, so that it changes what is stated, not what is
    measured."""
    cfg = config or SizingConfig()
    if not (cfg.largest_width and cfg.tall_doubt):
        return list(estimates)
    return [
        _stated(e, tall_doubt(e.silhouette, cfg, fx) * e.diameter, shared=True)
        if e.silhouette is not None and e.method.startswith("silhouette")
        else e
        for e in estimates
    ]


def _stated(e: FruitEstimate, extra: float, shared: bool = False) -> FruitEstimate:
    """``e`` with ``extra`` (metres) joined to its diameter's stated std in quadrature, and the
    confidence that follows; with ``shared`` (an error the same in every view of the fruit)
    joined to its ``diameter_shared_std`` too."""
    std = math.hypot(e.diameter_std, extra)
    common = math.hypot(e.diameter_shared_std, extra) if shared else e.diameter_shared_std
    return replace(
        e,
        diameter_std=std,
        diameter_shared_std=common,
        confidence=size_confidence(std, e.diameter),
    )
