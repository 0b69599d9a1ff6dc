"""The outline's radius in doubt where its own centre and its sphere's disagree
(``SilhouetteFit.center_doubt``, ``SizingConfig.center_doubt``)."""

import math
from dataclasses import replace

import numpy as np
import pytest

from pomona.errors import InputError
from pomona.rgbd.cone import center_doubt, fit_silhouette
from pomona.rgbd.outline import outline_reading
from pomona.rgbd.sizing_config import SizingConfig, field_sizing
from spheres import CAM, render_spheres


def _arc(r, degrees, n=200):
    t = np.radians(np.linspace(-degrees / 2, degrees / 2, n))
    return np.stack([r * np.cos(t), r * np.sin(t)], axis=1)


def test_a_short_arcs_radius_follows_its_centre_a_closed_outlines_does_not():
    r, delta = 0.03, 0.004
    toward = np.array([delta, 0.0, 1.0])  # the other centre nearer the arc
    away = np.array([-delta, 0.0, 1.0])
    short = _arc(r, 30)
    # A 30-degree arc: the radius moves with the centre one to one (cos 7.5 deg at the median).
    assert abs(center_doubt(short, np.zeros(2), toward) + delta) < 0.03 * delta
    assert abs(center_doubt(short, np.zeros(2), away) - delta) < 0.03 * delta
    # A closed outline: only by delta^2 / 2r (0.07 delta here).
    closed = _arc(r, 360, 720)[:-1]
    assert abs(center_doubt(closed, np.zeros(2), toward)) < 0.1 * delta
    # Half an outline, the other centre along its chord: hardly any either.
    half = _arc(r, 180)
    assert abs(center_doubt(half, np.zeros(2), np.array([0.0, delta, 1.0]))) < 0.15 * delta


def _hole_view(offset_px=12.0, hole_px=12.0):
    """A fruit 40 mm in radius at 0.6 m seen through a round gap in leaves without depth
    around it (its edges read as free limb): (mask, depth, fruit centre ray, gap's
    median distance from the fruit's centre less its radius, tangent units)."""
    center = np.array([0.0, 0.0, 0.6])
    ids, depth = render_spheres([(center, 0.04)])
    u, v = np.meshgrid(np.arange(CAM.width), np.arange(CAM.height))
    cu, cv = CAM.cx + offset_px, CAM.cy
    hole = np.hypot(u - cu, v - cv) <= hole_px
    mask = (ids == 1) & hole
    depth = np.where(mask, depth, 0.0)  # nothing outside the gap to tell an occluder
    t = np.linspace(0, 2 * np.pi, 3600, endpoint=False)
    edge = np.stack([offset_px + hole_px * np.cos(t), hole_px * np.sin(t)], 1) / CAM.fx
    expected = float(np.median(np.hypot(edge[:, 0], edge[:, 1]))) - hole_px / CAM.fx
    return mask, depth, center / np.linalg.norm(center), expected


def test_a_gap_in_the_leaves_read_as_the_limb_puts_the_outline_radius_in_doubt():
    mask, depth, ray, expected = _hole_view()
    sil = fit_silhouette(mask, CAM, depth, center_prior=(ray, 0.002))
    assert sil.free_fraction > 0.9  # every edge of the gap taken for the fruit's limb
    assert abs(sil.center_doubt - expected) < 0.2 * expected
    off = replace(field_sizing(), center_doubt=0.0)
    on = field_sizing()
    assert on.center_doubt == 0.5 and SizingConfig().center_doubt == 0.0
    o_off = outline_reading(sil, mask, depth, CAM, off)
    o_on = outline_reading(sil, mask, depth, CAM, on)
    # The gap reads the fruit small (its circle, 20 mm against 40), and says so only with the
    # doubt: half of what the fruit's centre makes to the radius, ~5 mm here.
    assert o_off.radius < 0.03
    assert o_off.radius_se < 0.001
    dist = float(np.linalg.norm(o_on.center))
    t_m = math.sqrt(float(sil.tan_axes[0] * sil.tan_axes[1]))
    want = 0.5 * dist * abs(sil.center_doubt) / math.sqrt(1 + t_m**2)
    assert want > 0.003
    assert math.isclose(o_on.radius_se**2, o_off.radius_se**2 + want**2, rel_tol=1e-9)
    assert o_on.radius == o_off.radius  # stated, the measurement unchanged


def test_a_well_seen_fruit_is_not_put_in_doubt_by_a_sphere_a_little_off():
    center = np.array([0.02, -0.01, 0.8])
    ids, depth = render_spheres([(center, 0.04)])
    wrong = center + np.array([0.004, 0.0, 0.0])  # the sphere's centre 4 mm off
    sil = fit_silhouette(ids == 1, CAM, depth, center_prior=(wrong / np.linalg.norm(wrong), 0.002))
    # A closed outline: delta^2 / 2r (0.05 delta) and the pixel grid's share, against delta for
    # a short arc.
    assert abs(sil.center_doubt) < 0.15 * 0.004 / 0.8
    on, off = field_sizing(), replace(field_sizing(), center_doubt=0.0)
    r_on = outline_reading(sil, ids == 1, depth, CAM, on).radius_se
    r_off = outline_reading(sil, ids == 1, depth, CAM, off).radius_se
    # Under a sixth of the 2 mm (half the 4 mm) the same disagreement costs a short arc.
    assert math.sqrt(r_on**2 - r_off**2) < 0.3e-3


@pytest.mark.parametrize("bad", [-0.1, float("nan")])
def test_a_negative_share_is_refused(bad):
    with pytest.raises(InputError, match="center_doubt"):
        SizingConfig(center_doubt=bad)
