"""Tall or flat: the largest width's doubt (``SizingConfig.tall_doubt``,
``pomona.rgbd.outline.tall_probability``).

A fruit of revolution always shows its equator as one axis of its outline; the other is its stem
axis foreshortened. A flat fruit's equator is the major axis, a tall one's the minor: the
outline's axes alone say which only through a prior on the fruit's aspect."""

from __future__ import annotations

import itertools
import math
from dataclasses import replace

import numpy as np
import pytest

from pomona.rgbd.estimate import FruitEstimate
from pomona.rgbd.outline import outline_reading, tall_doubt, tall_probability
from pomona.rgbd.population import state_tall_doubt
from pomona.rgbd.silhouette import fit_silhouette
from pomona.rgbd.sizing_config import field_sizing
from spheres import CAM


@pytest.mark.parametrize("prior", [(-0.07, 0.1), (0.0, 0.1), (0.1, 0.05)])
@pytest.mark.parametrize("ratio", [1.02, 1.08, 1.15])
def test_tall_probability_is_the_share_of_tall_fruit_among_outlines_of_that_ratio(prior, ratio):
    """Against a direct simulation: aspects from the prior, stems in any direction."""
    rng = np.random.default_rng(3)
    k = np.exp(rng.normal(prior[0], prior[1], 2_000_000))
    u = rng.random(len(k))
    seen = np.sqrt(u**2 + k**2 * (1 - u**2))
    r = np.maximum(seen, 1 / seen)
    near = np.abs(np.log(r) - math.log(ratio)) < 0.005
    want = float(np.mean(k[near] > 1))
    got = tall_probability(ratio, 0.005 / math.sqrt(3), prior)
    assert abs(got - want) < 0.03, (got, want, int(near.sum()))


def test_tall_probability_limits():
    apple = (-0.07, 0.1)
    p = [tall_probability(r, 0.02, apple) for r in (1.0, 1.05, 1.1, 1.2, 1.4)]
    assert all(a > b for a, b in itertools.pairwise(p))
    assert p[-1] < 0.01  # no apple is that tall: a flat one seen from the side
    assert tall_probability(1.1, 0.02, (0.2, 0.05)) > 0.9  # a tall cultivar


@pytest.mark.parametrize("ratio", [1.6, 2.0, 3.0])
def test_tall_probability_beyond_every_aspect_the_prior_gives(ratio):
    """An outline more elongated than the prior's extremes, known sharply (every likelihood
    underflows): the likeliest extreme still decides, not the grid."""
    assert tall_probability(ratio, 0.001, (-0.07, 0.1)) < 0.01  # the flattest apple explains it
    assert tall_probability(ratio, 0.001, (0.2, 0.05)) > 0.99  # the tallest of a tall cultivar


def _side_on(a, c, dist, cam=CAM):
    """(ids, depth): a fruit of revolution (equatorial half-axis ``a``, stem half-axis ``c``)
    at ``dist`` on the optical axis, its stem along the image's x axis."""
    rays = cam.pixel_rays()
    d = rays / np.linalg.norm(rays, axis=-1, keepdims=True)
    w = np.array([1 / c**2, 1 / a**2, 1 / a**2])
    cen = np.array([0.0, 0.0, dist])
    qa = (d**2) @ w
    qb = -2 * (d * cen) @ w
    qc = float(cen**2 @ w) - 1
    disc = qb**2 - 4 * qa * qc
    hit = disc > 0
    t = (-qb - np.sqrt(np.where(hit, disc, 0))) / (2 * qa)
    return hit.astype(int), np.where(hit, t * d[..., 2], 2.5)


def test_the_doubt_is_stated_where_the_outline_cannot_tell():
    # A 1 px mask edge in the axes' ratio (the profile's 0.8 px knows it sharper, so that a
    # side-on tall fruit's doubt is 39 % of its error here rather than 43 %).
    a, cfg = 0.04, replace(field_sizing(), mask_edge_px=1.0)
    assert cfg.tall_doubt and cfg.largest_width
    share = {}
    for c in (0.031, 0.046):  # flat (aspect 0.78), tall (1.15), both from the side
        ids, depth = _side_on(a, c, 1.0)
        mask = ids == 1
        sil = fit_silhouette(mask, CAM, depth, config=cfg.silhouette)
        got = outline_reading(sil, mask, depth, CAM, cfg).diameter
        doubt = tall_doubt(sil, cfg, CAM.fx) * got
        err, spread = got - 2 * a, 2 * abs(a - c)
        # Between the reading's error if flat (a tenth of the axes' gap) and if tall.
        assert 0.1 * spread <= doubt <= 0.9 * spread
        share[c > a] = doubt / spread
        if c > a:
            # A tall fruit from the side reads its height: the doubt covers most of that error.
            assert err > 0.004 and doubt > 0.4 * err
        else:
            assert abs(err) < 0.003
        # Stated after the measurement, for outline-sized fruit only.
        est = FruitEstimate(
            np.array([0, 0, 1.0]), got, 0.002, np.full(3, 0.001), 1.0, 0.9, "silhouette+sphere",
            500, silhouette=sil,
        )  # fmt: skip
        (out, sph) = state_tall_doubt([est, replace(est, method="sphere")], CAM.fx, cfg)
        assert out.diameter == got and out.diameter_std == pytest.approx(math.hypot(0.002, doubt))
        # The same error in every view of the fruit: the part a track does not average away.
        assert out.diameter_shared_std == pytest.approx(doubt) and est.diameter_shared_std == 0
        assert sph == replace(est, method="sphere")
        (plain,) = state_tall_doubt([est], CAM.fx, replace(cfg, tall_doubt=False))
        assert plain == est
    # The flatter outline (axes 0.78 to one) is likelier a flat fruit's.
    assert share[False] < share[True]


def test_the_doubt_is_the_rms_of_the_relative_error_among_outlines_of_that_ratio():
    """Fruits of revolution from the prior, stems in any direction, their outline's axes noisy
    as ``tall_doubt`` says (``mask_edge_px`` on a 24 px radius): among outlines of about the
    same axis ratio the reading's relative error has the RMS the doubt states (the doubt
    alone: no other error here)."""
    f_px, tan_r, sig = 600.0, 0.04, 0.01
    cfg = replace(field_sizing(), mask_edge_px=sig * tan_r * f_px)
    w, (mu, sd) = cfg.minor_weight, cfg.silhouette.aspect_prior
    rng = np.random.default_rng(7)
    n = 8000
    k, u = np.exp(rng.normal(mu, sd, n)), rng.random(n)
    eq = np.exp(rng.normal(0, sig / math.sqrt(2), n))  # the equator is 1
    stem = np.sqrt(u**2 + k**2 * (1 - u**2)) * np.exp(rng.normal(0, sig / math.sqrt(2), n))
    big, small = np.maximum(eq, stem), np.minimum(eq, stem)
    reading = big - w * (big - small)
    rel_err = (reading - 1.0) / reading
    ids, depth = _side_on(0.04, 0.04, 1.0)
    sil = fit_silhouette(ids == 1, CAM, depth, config=cfg.silhouette)
    sil = replace(sil, tan_radius=tan_r, tan_radius_std=0.0)
    share = np.array(
        [
            tall_doubt(replace(sil, tan_axes=tan_r * np.array([a, b])), cfg, f_px)
            for a, b in zip(eq, stem, strict=True)
        ]
    )
    ratio = big / small
    for lo, hi in ((1.02, 1.06), (1.06, 1.12), (1.12, 1.3)):
        m = (ratio >= lo) & (ratio < hi)
        z2 = float(np.mean(rel_err[m] ** 2) / np.mean(share[m] ** 2))
        assert 0.75 < z2 < 1.3, (lo, hi, int(m.sum()), z2)
