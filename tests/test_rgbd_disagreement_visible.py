"""The gap between a fruit's size and its sphere's, stated only for fruit seen under a share
(``SizingConfig.disagreement_visible``, :func:`pomona.rgbd.population.state_disagreement`)."""

import math
from dataclasses import replace

import numpy as np
import pytest

from pomona.errors import InputError
from pomona.fit import SphereFit
from pomona.rgbd.estimate import FruitEstimate
from pomona.rgbd.population import state_disagreement
from pomona.rgbd.sizing_config import SizingConfig, field_sizing


def _est(visible, d=0.076, sphere_d=0.066, std=0.002):
    sph = SphereFit(
        center=np.array([0.0, 0.0, 1.3]),
        radius=sphere_d / 2,
        inliers=np.ones(200, bool),
        rmse=0.002,
        center_std=np.full(3, 0.002),
        radius_std=0.002,
        n_points=200,
        method="ransac",
    )
    return FruitEstimate(
        center=np.array([0.0, 0.0, 1.3]),
        diameter=d,
        diameter_std=std,
        center_std=np.full(3, 0.002),
        visible_fraction=visible,
        confidence=0.9,
        method="silhouette+sphere",
        n_points=200,
        sphere=sph,
    )


def test_the_field_profile_states_the_gap_only_for_fruit_seen_under_half():
    cfg = field_sizing()
    assert cfg.disagreement_visible == 0.5 and cfg.disagreement == 0.5
    hidden, half, seen = state_disagreement([_est(0.3), _est(0.5), _est(0.95)], cfg)
    # 10 mm between the size and the sphere: half of it joins the hidden fruit's 2 mm.
    assert math.isclose(hidden.diameter_std, math.hypot(0.002, 0.005), rel_tol=1e-12)
    assert hidden.confidence < _est(0.3).confidence
    # From half seen on, the stated uncertainty is the fit's own, not the sphere's error.
    assert half.diameter_std == 0.002 and seen.diameter_std == 0.002
    assert seen.confidence == _est(0.95).confidence
    # What is measured does not move.
    assert [e.diameter for e in (hidden, half, seen)] == [0.076] * 3


def test_the_defaults_state_the_gap_for_every_fruit():
    cfg = SizingConfig()
    assert cfg.disagreement_visible is None
    for v in (0.2, 0.7, 1.0):
        (out,) = state_disagreement([_est(v)], cfg)
        assert math.isclose(out.diameter_std, math.hypot(0.002, 0.005), rel_tol=1e-12)
    # The bound is the one thing it adds: above every share it is the defaults again.
    wide = replace(cfg, disagreement_visible=1.01)
    assert state_disagreement([_est(1.0)], wide)[0].diameter_std == pytest.approx(
        math.hypot(0.002, 0.005), rel=1e-12
    )


@pytest.mark.parametrize("bad", [0.0, -0.5, float("nan")])
def test_a_bound_that_is_no_share_is_refused(bad):
    with pytest.raises(InputError, match="disagreement_visible"):
        SizingConfig(disagreement_visible=bad)
