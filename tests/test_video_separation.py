"""The views a fruit needs (``VideoConfig.min_views``) count keyframes far enough apart."""

from dataclasses import replace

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


def test_a_well_seen_fruit_far_from_the_others_is_counted_though_unsized():
    """A sphere seen in 6 keyframes 8 degrees apart whose fit is held too uncertain (a
    max_relative_std no fit meets) is not sized; far_unsized counts it with its fit's std when
    no counted fruit lies near it, and not when one does or when it is seen too seldom."""
    from pomona.pipelines.video import far_unsized
    from pomona.records import make_record

    views = _views([0, 8, 16, 24, 32, 40])
    tracks = (_track(6),)
    cfg = VideoConfig(
        masks_dir="given",
        fit_threads=1,
        max_relative_std=1e-6,
        unsized_views=6,
        outlier_spreads=None,
    )
    records, _, n_out = measure_tracks(views, tracks, None, cfg, metric=True)
    assert (records, n_out) == ([], 1)
    out, out_kept, n = far_unsized([], [], views, tracks, cfg, metric=True)
    assert n == 1 and out_kept == [tracks[0]] and out[0].id == 1
    assert out[0].diameter == pytest.approx(2 * RADIUS, abs=1.5e-3)
    assert np.linalg.norm(out[0].center - CENTER) < 2e-3 and 0 < out[0].diameter_std < 0.01
    near = make_record(
        center=CENTER + np.array([0.1, 0.0, 0.0]), center_std=np.full(3, 0.002), diameter=0.07,
        diameter_std=0.003, method="outline", score=1.0, id=1, views=9, reference="world",
    )  # fmt: skip
    # the near fruit lies 1.43 sums of the radii away
    assert far_unsized([near], ["n"], views, tracks, replace(cfg, unsized_sep=1.4), True)[2] == 1
    assert far_unsized([near], ["n"], views, tracks, replace(cfg, unsized_sep=1.5), True)[2] == 0
    assert far_unsized([], [], views, tracks, replace(cfg, unsized_views=7), True)[2] == 0
    # its cameras span 40 degrees as seen from it: a narrower arc leaves its depth unknown
    from pomona.pipelines.video import view_span

    assert np.degrees(view_span(CENTER, tracks[0], views)) == pytest.approx(40.0, abs=0.5)
    assert far_unsized([], [], views, tracks, replace(cfg, unsized_span_deg=39), True)[2] == 1
    assert far_unsized([], [], views, tracks, replace(cfg, unsized_span_deg=41), True)[2] == 0
    # off for given instance maps unless asked, on (4) for a segmenter's masks
    from pomona.pipelines.video import unsized_views

    assert unsized_views(VideoConfig(masks_dir="given")) == 0 and unsized_views(VideoConfig()) == 4
    given = replace(cfg, unsized_views=None)
    assert far_unsized([], [], views, tracks, given, True)[2] == 0
    with pytest.raises(InputError, match="unsized_views"):
        VideoConfig(unsized_views=2)
    with pytest.raises(InputError, match="unsized_span_deg"):
        VideoConfig(unsized_span_deg=-1.0)
