"""A track whose every instance lies inside a counted fruit's projected disc is pieces of that
fruit, not a fruit (``VideoConfig.drop_pieces``, :func:`pomona.pipelines.video.drop_pieces`)."""

from dataclasses import replace

import numpy as np
import pytest

from pomona.camera import CameraIntrinsics
from pomona.pipelines.video import VideoConfig, drop_pieces, inside_counted
from pomona.records import make_record
from pomona.segment2d import Instance
from pomona.video.associate import FruitTrack, View, projected_disc

HOST, R = np.array([0.0, 0.0, 0.6]), 0.035
# a fruit touching the host on its right (centres 75 mm apart, radii 35 mm)
SIDE = HOST + np.array([0.075, 0.0, 0.0])
CAM = CameraIntrinsics(320, 240, 400.0, 400.0, 159.5, 119.5)
U, V = np.meshgrid(np.arange(320.0), np.arange(240.0))


def _pose(a):
    rot = np.array([[np.cos(a), 0, -np.sin(a)], [0, 1, 0], [np.sin(a), 0, np.cos(a)]])
    eye = HOST - 0.6 * rot[2]
    return np.hstack([rot, (-rot @ eye)[:, None]])


def _silhouette(pose, c, r):
    rays = np.stack([(U - CAM.cx) / CAM.fx, (V - CAM.cy) / CAM.fy, np.ones_like(U)], -1)
    rays /= np.linalg.norm(rays, axis=-1, keepdims=True)
    cc = pose[:, :3] @ c + pose[:, 3]
    along = rays @ cc
    return (cc @ cc) - along**2 < r**2


def _blob(uv, rho):
    return (U - uv[0]) ** 2 + (V - uv[1]) ** 2 <= rho**2


def _scene(piece_offset_px=(6.0, 3.0)):
    """Five views 10 degrees apart. Instances per view: 0 the host's silhouette less 1, a 4 px
    piece of it (a leaf cut it off) ``piece_offset_px`` from its projected centre, and 2 the
    touching side fruit's silhouette where the host does not hide it, except in view 0, where
    only a small blob of it shows, inside the host's disc (the rest hidden by leaves)."""
    views = []
    for k, a in enumerate(np.radians([0, 10, 20, 30, 40])):
        pose = _pose(a)
        uv, _ = projected_disc(View("p", pose, CAM, ()), HOST, R)
        host = _silhouette(pose, HOST, R)
        piece = _blob(uv + np.asarray(piece_offset_px), 4.0)
        side = _silhouette(pose, SIDE, R) & ~host
        if k == 0:
            side = _blob(uv - np.array([10.0, 0.0]), 3.0)
        insts = (host & ~piece & ~side, piece & ~side, side)
        views.append(View(f"v{k}", pose, CAM, tuple(Instance.from_mask(m, 1.0) for m in insts)))
    return views


def _record(center, diameter, n_views, rel_std=0.05):
    return make_record(
        center=center, center_std=np.full(3, 0.002), diameter=diameter,
        diameter_std=rel_std * diameter, method="outline", score=1.0, id=1, views=n_views,
        reference="world",
    )  # fmt: skip


def _tracks():
    host = FruitTrack(tuple((v, 0) for v in range(5)), HOST, R)
    piece = FruitTrack(tuple((v, 1) for v in range(3)), HOST + 0.05, 0.02)
    side = FruitTrack(tuple((v, 2) for v in range(3)), SIDE, R)
    return host, piece, side


def test_the_pieces_of_a_counted_fruit_are_dropped_a_touching_fruit_is_kept():
    """The piece track (all its instances inside the host's disc, fitted elsewhere: 50 mm off)
    goes; the side fruit, one of whose three instances shows only inside the host's disc, stays:
    every instance must be inside, not some. The rest are numbered again."""
    views = _scene()
    host, piece, side = _tracks()
    records = [
        _record(HOST, 2 * R, 5),
        _record(HOST + np.array([0.0, 0.0, 0.05]), 0.05, 3, rel_std=0.2),
        _record(SIDE, 2 * R, 3),
    ]
    cfg = VideoConfig()
    out, kept, n = drop_pieces(records, [host, piece, side], views, cfg)
    assert n == 1 and kept == [host, side]
    assert [r.id for r in out] == [1, 2] and out[1].diameter == pytest.approx(2 * R)
    # off: nothing dropped
    off = drop_pieces(records, [host, piece, side], views, replace(cfg, drop_pieces=False))
    assert off[2] == 0 and off[1] == [host, piece, side]


def test_the_host_disc_is_the_counted_fruits_own_not_the_piece_tracks():
    """Judged against the other fruits only: a track alone (its own disc holds its instances)
    is kept, and so is the host when the piece is the only other fruit (the host's silhouette
    does not lie in the piece's small disc)."""
    views = _scene()
    host, piece, side = _tracks()
    acfg = VideoConfig().associate
    piece_rec = _record(HOST + np.array([0.0, 0.0, 0.05]), 0.05, 3)
    host_rec = _record(HOST, 2 * R, 5)
    assert inside_counted(piece, views, [host_rec], acfg)
    assert not inside_counted(piece, views, [], acfg)
    assert not inside_counted(host, views, [piece_rec], acfg)
    assert not inside_counted(FruitTrack((), HOST, R), views, [host_rec], acfg)
    records = [host_rec, _record(SIDE, 2 * R, 3)]
    assert drop_pieces(records, [host, side], views, VideoConfig())[1:] == ([host, side], 0)


def test_a_piece_half_outside_the_disc_is_kept():
    """At the association's containment (0.8 for a segmenter's masks): a blob whose centre lies
    on the widened disc's rim has about a third of its pixels inside (the rim curves away), so
    the track is kept; one well inside is dropped."""
    views = _scene()
    _, piece, _ = _tracks()
    rho = projected_disc(views[0], HOST, R)[1]
    reach = 1.15 * rho + 1.5
    edge = _scene(piece_offset_px=(0.0, -reach))
    host_rec = _record(HOST, 2 * R, 5)
    acfg = replace(VideoConfig().associate, containment=0.8)
    assert not inside_counted(piece, edge, [host_rec], acfg)
    assert inside_counted(piece, views, [host_rec], acfg)


def test_of_two_tracks_of_one_fruit_the_less_seen_goes_not_both():
    """Two records of the same sphere (each track's instances inside the other's disc): the one
    seen in fewer keyframes is dropped, the other kept."""
    views = _scene()
    host, _, _ = _tracks()
    again = FruitTrack(tuple((v, 0) for v in range(3)), HOST, R)
    records = [_record(HOST, 2 * R, 3), _record(HOST + 1e-3, 2 * R, 5)]
    out, kept, n = drop_pieces(records, [again, host], views, VideoConfig())
    assert n == 1 and kept == [host] and out[0].views == 5


def test_a_fruit_vouches_only_for_the_disc_its_size_is_sure_of():
    """The host's disc is the one its diameter less its stated std projects: a piece at 0.8 of
    the host's projected radius from its centre lies inside a well-sized host (std 5 %) and is
    dropped, but not inside one sized with a std of 40 % (a merged pair sized too large holds
    its true neighbour in its full disc), so it is kept."""
    _, rho = projected_disc(_scene()[0], HOST, R)
    views = _scene(piece_offset_px=(0.0, -0.8 * rho))
    host, piece, _ = _tracks()
    acfg = VideoConfig().associate
    assert inside_counted(piece, views, [_record(HOST, 2 * R, 5, rel_std=0.05)], acfg)
    assert not inside_counted(piece, views, [_record(HOST, 2 * R, 5, rel_std=0.4)], acfg)
    doubtful = [_record(HOST, 2 * R, 5, rel_std=0.4), _record(HOST + 0.05, 0.05, 3)]
    assert drop_pieces(doubtful, [host, piece], views, VideoConfig())[2] == 0
