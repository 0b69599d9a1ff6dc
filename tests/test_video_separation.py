"""The views a fruit needs (``VideoConfig.min_views``) count keyframes far enough apart."""

import numpy as np
import pytest

from pomona.errors import InputError
from pomona.pipelines.video import VideoConfig, distinct_views, measure_tracks

CENTER, RADIUS = np.array([0.0, 0.0, 0.6]), 0.035


def _views(angles_deg):
    """320x240 views of one sphere (exact silhouette) from 0.6 m, turned by ``angles_deg``
    round the vertical through it."""
    from pomona.camera import CameraIntrinsics
    from pomona.segment2d import Instance
    from pomona.video.associate import View

    cam = CameraIntrinsics(320, 240, 400.0, 400.0, 159.5, 119.5)
    u, v = np.meshgrid(np.arange(320.0), np.arange(240.0))
    rays = np.stack([(u - cam.cx) / cam.fx, (v - cam.cy) / cam.fy, np.ones_like(u)], -1)
    rays /= np.linalg.norm(rays, axis=-1, keepdims=True)
    views = []
    for a in np.radians(angles_deg):
        r = np.array([[np.cos(a), 0, -np.sin(a)], [0, 1, 0], [np.sin(a), 0, np.cos(a)]])
        eye = CENTER - 0.6 * r[2]
        pose = np.hstack([r, (-r @ eye)[:, None]])
        cc = r @ CENTER + pose[:, 3]
        along = rays @ cc
        mask = (cc @ cc) - along**2 < RADIUS**2
        views.append(View(f"v{len(views)}", pose, cam, (Instance.from_mask(mask, 1.0),)))
    return views


def _track(n):
    from pomona.video.associate import FruitTrack

    return FruitTrack(tuple((v, 0) for v in range(n)), CENTER + 0.002, RADIUS)


def test_distinct_views_counts_views_the_separation_apart():
    views = _views([0, 1, 2, 3, 6, 6.5])
    t = _track(len(views))
    assert distinct_views(t, views, np.radians(2.5)) == 3  # 0, 3 and 6 degrees
    assert distinct_views(t, views, np.radians(0.9)) == 5  # 6.5 is 0.5 from 6
    assert distinct_views(t, views, 0.0) == 6


@pytest.mark.parametrize("angles, counted", [([0, 1, 2, 3], False), ([0, 10, 20, 30], True)])
def test_nearly_the_same_views_are_not_a_fruits_min_views(angles, counted):
    """Four keyframes 1 degree apart are two views' evidence at the default 2.5 degrees, under
    min_views 3: not sized, not counted. The same sphere seen 10 degrees apart is sized."""
    views = _views(angles)
    cfg = VideoConfig(masks_dir="given", fit_threads=1, outlier_spreads=None)
    records, _, n_out = measure_tracks(views, (_track(4),), None, cfg, metric=True)
    assert (len(records), n_out) == ((1, 0) if counted else (0, 1))
    if counted:
        assert records[0].diameter == pytest.approx(2 * RADIUS, abs=1.5e-3)


def test_min_view_separation_is_checked():
    with pytest.raises(InputError, match="min_view_separation_deg"):
        VideoConfig(min_view_separation_deg=-1.0)
