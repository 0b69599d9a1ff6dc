"""The shared part of a view's diameter std (``FrameFruits.diameter_shared_std``): an error the
same in every view of a fruit (a tall fruit's outline read by its height) is fused as fully
correlated, the rest of the std as correlated by ``TrackOptions.view_correlation``.

Six fruits seen from the same place in three frames, each view's diameter 4 mm uncertain, 3 mm
of it shared: n views fuse to ``sqrt(u^2 (1 + rho (n - 1)) / n + c^2)``, ``u^2 = s^2 - c^2``."""

from __future__ import annotations

import numpy as np
import pytest

from pomona.errors import InputError
from pomona.pipelines.tracking import track_records
from pomona.records import make_record, with_fused
from pomona.rgbd.track import FrameFruits, TrackOptions, track_fruits
from test_track_view_correlation import CENTRES, CSTD, DIAMS

SD, SHARED = 0.004, 0.003


def _frames(shared, offsets=(0.0, 0.0, 0.0)):
    return [
        FrameFruits(CENTRES, DIAMS + off, np.full(6, SD), np.tile(CSTD, (6, 1)), shared)
        for off in offsets
    ]


@pytest.mark.parametrize("rho", [0.0, 0.5])
def test_the_shared_part_is_not_averaged_away(rho):
    tr = track_fruits(_frames(np.full(6, SHARED)), TrackOptions(view_correlation=rho))
    assert all(f.views == 3 for f in tr.fused.values())
    u2 = SD**2 - SHARED**2
    want = np.sqrt(u2 * (1 + 2 * rho) / 3 + SHARED**2)
    np.testing.assert_allclose(tr.diameter_std[0], want, rtol=1e-9)
    # Surer than one view, less sure than the whole std correlated by rho would say.
    plain = track_fruits(_frames(None), TrackOptions(view_correlation=rho)).diameter_std[0]
    np.testing.assert_allclose(plain, SD * np.sqrt((1 + 2 * rho) / 3), rtol=1e-9)
    assert (tr.diameter_std[0] > plain * 1.1).all() and (tr.diameter_std[0] < SD).all()
    np.testing.assert_allclose(tr.diameter[0], DIAMS)  # what is measured is unchanged
    # The centres do not share it.
    want_c = np.tile(CSTD[:2], (6, 1)) * np.sqrt((1 + 2 * rho) / 3)
    np.testing.assert_allclose(tr.center_std[0][:, :2], want_c)


def test_a_wholly_shared_std_stays_whole_and_none_is_as_before():
    tr = track_fruits(_frames(np.full(6, SD)), TrackOptions(view_correlation=0.5))
    np.testing.assert_allclose(tr.diameter_std[0], SD, rtol=1e-9)
    zero = track_fruits(_frames(np.zeros(6))).diameter_std[0]
    np.testing.assert_array_equal(zero, track_fruits(_frames(None)).diameter_std[0])


def test_views_scattering_beyond_their_own_part_widen_it():
    """Views 3 mm apart each way: within their whole 4 mm std (no widening without the shared
    part) but beyond their own sqrt(7) mm, whose Birge ratio widens the own part only."""
    a, rho = 0.003, 0.5
    frames = _frames(np.full(6, SHARED), offsets=(-a, 0.0, a))
    tr = track_fruits(frames, TrackOptions(view_correlation=rho))
    u2 = SD**2 - SHARED**2
    chi2 = (2 * a**2 / u2) / 2
    assert chi2 > 1
    want = np.sqrt(u2 * (1 + 2 * rho) / 3 * chi2 + SHARED**2)
    np.testing.assert_allclose(tr.diameter_std[0], want, rtol=1e-9)
    plain = track_fruits(_frames(None, offsets=(-a, 0.0, a)), TrackOptions(view_correlation=rho))
    np.testing.assert_allclose(plain.diameter_std[0], SD * np.sqrt((1 + 2 * rho) / 3), rtol=1e-9)


@pytest.mark.parametrize("bad", [-0.001, SD * 1.01])
def test_a_shared_part_outside_the_std_is_refused(bad):
    with pytest.raises(InputError, match="shared diameter uncertainty"):
        FrameFruits(CENTRES, DIAMS, np.full(6, SD), np.tile(CSTD, (6, 1)), np.full(6, bad))


def test_records_carry_the_shared_part_to_the_tracker():
    def rec(k, c, d, j, shared):
        return make_record(
            center=c, center_std=CSTD, diameter=d, diameter_std=SD, method="silhouette",
            score=0.9, id=k + 1, frame=f"f{j}", diameter_shared_std=shared,
        )  # fmt: skip

    pairs = list(zip(CENTRES, DIAMS, strict=True))
    frames = [
        (f"f{j}", [rec(k, c, d, j, SHARED) for k, (c, d) in enumerate(pairs)]) for j in range(4)
    ]
    out = track_records(frames, TrackOptions(view_correlation=0.5))
    u2 = SD**2 - SHARED**2
    np.testing.assert_allclose(
        out.records[1][2].diameter_std, np.sqrt(u2 * 2.5 / 4 + SHARED**2), rtol=1e-9
    )
    # A record's shared part is kept within its std.
    assert rec(0, CENTRES[0], DIAMS[0], 0, 2 * SD).diameter_shared_std == SD
    r = rec(0, CENTRES[0], DIAMS[0], 0, SHARED)
    fused = with_fused(r, center=r.center, center_std=CSTD, diameter=r.diameter,
                       diameter_std=0.002, track=1, views=3)  # fmt: skip
    assert fused.diameter_shared_std == 0.002 and fused.view.diameter_std == SD
