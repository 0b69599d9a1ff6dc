"""The tracker's view correlation (``TrackOptions.view_correlation``) and its field profile.

Six fruits seen from the same place in three frames, each view's diameter 4 mm uncertain and
all views agreeing (no Birge widening): n views of correlation rho fuse to an uncertainty of
s sqrt((1 + rho (n - 1)) / n), in the diameter and in the centre alike."""

from __future__ import annotations

import json

import numpy as np
import pytest

from pomona.cli.main import main
from pomona.errors import InputError
from pomona.io.rgbd import write_color_png, write_depth_png
from pomona.pipelines.tracking import track_records
from pomona.records import make_record
from pomona.rgbd.track import (
    FIELD_VIEW_CORRELATION,
    VIEW_CORRELATION,
    FrameFruits,
    TrackOptions,
    field_tracking,
    track_fruits,
    track_profile,
)

SD = 0.004
CENTRES = np.array(
    [[-0.3, -0.2, 1.2], [0.0, -0.25, 1.3], [0.3, -0.1, 1.25], [-0.2, 0.2, 1.35],
     [0.1, 0.15, 1.2], [0.35, 0.3, 1.4]]
)  # fmt: skip
DIAMS = np.array([0.070, 0.075, 0.080, 0.068, 0.085, 0.072])
CSTD = np.array([0.002, 0.002, 0.004])


def _frames(n=3):
    return [FrameFruits(CENTRES, DIAMS, np.full(6, SD), np.tile(CSTD, (6, 1))) for _ in range(n)]


@pytest.mark.parametrize("rho", [0.0, 0.2, 0.5, 0.9])
def test_fused_uncertainty_follows_the_view_correlation(rho):
    tr = track_fruits(_frames(3), TrackOptions(view_correlation=rho))
    assert len(tr.fused) == 6 and all(f.views == 3 for f in tr.fused.values())
    want = SD * np.sqrt((1 + 2 * rho) / 3)
    np.testing.assert_allclose(tr.diameter_std[0], want, rtol=1e-9)
    # The centre's covariance alike (views from one place: the information mean's, widened).
    f = tr.fused[0]
    np.testing.assert_allclose(np.sqrt(np.diag(f.center_cov)), CSTD * np.sqrt((1 + 2 * rho) / 3))
    np.testing.assert_allclose(tr.diameter[0], DIAMS)


def test_default_is_the_ideal_value_and_the_field_profile_raises_it():
    assert TrackOptions().view_correlation == VIEW_CORRELATION == 0.2
    assert track_profile("ideal") == TrackOptions()
    assert field_tracking().view_correlation == FIELD_VIEW_CORRELATION > VIEW_CORRELATION
    base = TrackOptions(window=3)
    assert track_profile("field", base) == field_tracking(base)
    assert track_profile("field", base).window == 3
    ideal = track_fruits(_frames(3), track_profile("ideal")).diameter_std[0]
    field = track_fruits(_frames(3), track_profile("field")).diameter_std[0]
    assert (field > ideal * 1.05).all()
    with pytest.raises(InputError, match="tracking profile"):
        track_profile("sunny")


@pytest.mark.parametrize("bad", [-0.1, 1.0, 1.5, float("nan"), float("inf"), "0.3", True, None])
def test_bad_view_correlations_are_refused(bad):
    with pytest.raises(InputError, match="view_correlation"):
        TrackOptions(view_correlation=bad)


def test_records_tracked_with_the_option():
    recs = [
        [
            make_record(
                center=c,
                center_std=CSTD,
                diameter=d,
                diameter_std=SD,
                method="silhouette",
                score=0.9,
                id=k + 1,
                frame=f"f{j}",
            )
            for k, (c, d) in enumerate(zip(CENTRES, DIAMS, strict=True))
        ]
        for j in range(4)
    ]
    frames = [(f"f{j}", r) for j, r in enumerate(recs)]
    lo = track_records(frames, TrackOptions(view_correlation=0.0))
    hi = track_records(frames, TrackOptions(view_correlation=0.6))
    np.testing.assert_allclose(lo.records[1][2].diameter_std, SD / 2)
    np.testing.assert_allclose(hi.records[1][2].diameter_std, SD * np.sqrt((1 + 1.8) / 4))
    assert hi.info["options"]["view_correlation"] == 0.6


def test_rgbd_cli_tracks_with_the_sizing_profile(tmp_path, capsys):
    """``pomona rgbd --sizing field`` tracks with the field profile (fruits.json says so)."""
    color = np.full((480, 640, 3), (60, 120, 50), np.uint8)
    write_color_png(tmp_path / "c.png", color)
    write_depth_png(tmp_path / "d.png", np.full((480, 640), 1.5))
    for profile, rho in (("field", FIELD_VIEW_CORRELATION), ("ideal", VIEW_CORRELATION)):
        out = tmp_path / profile
        rc = main(
            ["rgbd", "--color", str(tmp_path / "c.png"), "--depth", str(tmp_path / "d.png"),
             "--out", str(out), "--intrinsics", "realsense_d435_640", "--quiet",
             "--sizing", profile]
        )  # fmt: skip
        assert rc == 0, capsys.readouterr().err
        doc = json.loads((out / "fruits.json").read_text())
        assert doc["tracking"]["options"]["view_correlation"] == rho
