"""The video road end to end on a short generated video: counts, sizes, scale, reruns, errors."""

import json
from types import SimpleNamespace

import cv2
import numpy as np
import pytest

from pomona.errors import FitError, InputError
from pomona.eval.video import evaluate_video, read_video_run, read_video_truth
from pomona.io.video_outputs import write_video_outputs
from pomona.pipelines.video import VideoConfig, drop_duplicates, outline_config, run_video
from pomona.synth.video import VideoSpec, write_video_dataset
from pomona.video.scale import ScaleConfig

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def clip(tmp_path_factory):
    d = tmp_path_factory.mktemp("clip")
    spec = VideoSpec(
        seconds=2.0, fps=15, seed=3, resolution=(640, 360), n_fruits=14, blur_share=0.0
    )
    write_video_dataset(d, spec)
    return d


def _cfg(**kw):
    base = dict(every_nth=3, scale=ScaleConfig(marker_side_m=0.1))
    base.update(kw)
    return VideoConfig(**base)


@pytest.fixture(scope="module")
def truth_run(clip, tmp_path_factory):
    out = tmp_path_factory.mktemp("run")
    res = run_video(
        clip / "video.mp4", out, _cfg(masks_dir=str(clip / "instances")), clip / "intrinsics.json"
    )
    write_video_outputs(out, res, options={}, frame_names=True, title="t")
    return out, res


def test_true_masks_count_and_size_every_fruit(clip, truth_run):
    out, res = truth_run
    assert res.reconstruction.n_registered == len(res.keyframes.names)
    assert res.scale.source == "markers"
    m = evaluate_video(read_video_run(out), read_video_truth(clip / "truth.json"))
    assert abs(m.scale_error) < 0.005
    assert m.precision >= 0.9 and m.recall >= 0.85
    assert m.diameter_rmse < 0.004
    assert m.center_error < 0.01
    assert 0.5 < m.z_rms < 2.0


def test_outputs_are_written_and_readable(truth_run):
    out, res = truth_run
    doc = json.loads((out / "fruits.json").read_text())
    assert len(doc["fruits"]) == len(res.records)
    row = doc["fruits"][0]
    assert row["frame_of_reference"] == "world" and len(row["seen_in"]) >= 2
    classes, class_std = doc["video"]["size_classes"], doc["video"]["size_class_std"]
    assert list(classes) == list(class_std) and sum(classes.values()) == len(res.records)
    assert all(s >= 0 for s in class_std.values()) and max(class_std.values()) > 0
    cams = json.loads((out / "cameras.json").read_text())
    assert cams["units"] == "m" and cams["frames"][0]["image"].startswith("frame_")
    assert json.loads((out / "scale.json").read_text())["source"] == "markers"
    assert (out / "report.html").read_text().count("<img") >= 3
    assert (out / "clouds" / "fruits.ply").exists()
    assert list((out / "overlays").glob("*.jpg"))


def test_rerun_reuses_every_stage(clip, truth_run):
    out, res = truth_run
    # on one thread this time (the first run's fits on one per core): the same fruits
    cfg = _cfg(masks_dir=str(clip / "instances"), fit_threads=1)
    again = run_video(clip / "video.mp4", out, cfg, clip / "intrinsics.json")
    assert set(again.reused) == {"keyframes", "masks", "sfm"}
    np.testing.assert_array_equal(
        [r.diameter for r in again.records], [r.diameter for r in res.records]
    )
    with pytest.raises(InputError, match="fit_threads"):
        _cfg(fit_threads=0)


def test_without_markers_sizes_stay_in_model_units(clip, tmp_path):
    res = run_video(
        clip / "video.mp4", tmp_path, _cfg(masks_dir=str(clip / "instances"), scale=ScaleConfig())
    )
    assert res.scale.source == "none" and res.scale.warning
    write_video_outputs(tmp_path, res, options={}, frame_names=True, title="t")
    rows = json.loads((tmp_path / "fruits.json").read_text())["fruits"]
    assert rows and all("diameter_mm" not in r and r["units"] == "model" for r in rows)


def test_a_file_that_is_no_video_is_an_input_error(tmp_path):
    bad = tmp_path / "x.mp4"
    bad.write_bytes(b"not a video at all")
    with pytest.raises(InputError):
        run_video(bad, tmp_path / "o", _cfg())


def test_too_few_keyframes_is_an_input_error(clip, tmp_path):
    frames = tmp_path / "two"
    frames.mkdir()
    for n in ("frame_00000.png", "frame_00001.png"):
        (frames / n).write_bytes((clip / "frames" / n).read_bytes())
    with pytest.raises(InputError, match="keyframe"):
        run_video(frames, tmp_path / "o", _cfg(every_nth=1))


def test_no_fruit_is_an_input_error(clip, tmp_path):
    empty = tmp_path / "maps"
    empty.mkdir()
    for p in (clip / "instances").glob("*.png"):
        cv2.imwrite(str(empty / p.name), np.zeros((360, 640), np.uint16))
    with pytest.raises(InputError, match="no fruit"):
        run_video(clip / "video.mp4", tmp_path / "o", _cfg(masks_dir=str(empty)))


def test_images_that_do_not_register_are_a_fit_error(tmp_path):
    rng = np.random.default_rng(0)
    imgs, maps = tmp_path / "noise", tmp_path / "maps"
    imgs.mkdir()
    maps.mkdir()
    for k in range(6):
        cv2.imwrite(str(imgs / f"n{k}.png"), rng.integers(0, 255, (240, 320, 3), np.uint8))
        ids = np.zeros((240, 320), np.uint16)
        ids[100:130, 100:130] = 1
        cv2.imwrite(str(maps / f"n{k}.png"), ids)
    with pytest.raises(FitError, match="registered"):
        run_video(imgs, tmp_path / "o", _cfg(every_nth=1, masks_dir=str(maps)))


def test_colour_road_counts_most_fruits_without_double_counting(clip, truth_run, tmp_path):
    import shutil

    out = tmp_path / "colour"
    shutil.copytree(truth_run[0], out)  # the keyframes and the SfM model are reused
    res = run_video(clip / "video.mp4", out, _cfg(), clip / "intrinsics.json")
    assert "sfm" in res.reused and "masks" not in res.reused
    write_video_outputs(out, res, options={}, frame_names=True, title="c")
    m = evaluate_video(read_video_run(out), read_video_truth(clip / "truth.json"))
    # Measured on this clip (outlines snapped to the colour edges, the default for a
    # segmenter): 9 of 14 fruits, 1 false; RMSE 13.6 mm, median error 1.51 mm (3.58 mm on the
    # masks' own outlines, ``snap_edges=False``: a road that does not snap fails the median).
    assert m.precision >= 0.85 and m.recall >= 0.5, m.as_dict()
    assert m.diameter_rmse < 0.015
    assert np.median(np.abs(m.errors)) < 0.0025
    # Stated stds: one fruit is 30 mm off with the snap or without (-29.9 / -34.1 mm, z -4.6 /
    # -3.9: a wrong track), alone 21 of the 28 summed z squared (z RMS 1.77 with it). The other
    # eight read z RMS 0.94 (0.73 unsnapped), 7 of 9 within 2 std; stds 2x too small or too
    # large leave 0.5-1.5.
    z = np.sort(np.abs(m.errors / m.stds))
    assert 0.5 < np.sqrt(np.mean(z[:-1] ** 2)) < 1.5, z
    assert np.mean(z <= 2) >= 0.7 and m.z_rms < 2.5, z


def test_colour_road_at_a_working_resolution_sizes_in_the_full_frames_world(
    clip, truth_run, tmp_path
):
    """Masks, association and fits on keyframes resized to 427x240 (the SfM and the markers on
    the full 640x360 frames): the sizes stay metric and what the user sees is at the full size.
    Measured: 7 of 14 fruits, 1 false, median error 3.9 mm (full frames: 9 of 14, 1 false,
    1.5 mm), without ``unsized_views`` (with its default 4 two more false fruits here: tracks
    of 5-8 views sized 50-85 mm +- 29-51 mm; full frames unchanged)."""
    import shutil

    out = tmp_path / "working"
    shutil.copytree(truth_run[0], out)
    cfg = _cfg(working_short_px=240, unsized_views=0)
    res = run_video(clip / "video.mp4", out, cfg, clip / "intrinsics.json")
    assert "sfm" in res.reused and "masks" not in res.reused
    assert all(i.shape == (360, 640) for insts in res.instances.values() for i in insts)
    write_video_outputs(out, res, options={}, frame_names=True, title="w")
    assert json.loads((out / "cameras.json").read_text())["intrinsics"]["width"] == 640
    m = evaluate_video(read_video_run(out), read_video_truth(clip / "truth.json"))
    assert m.precision >= 0.8 and m.recall >= 0.45, m.as_dict()
    assert np.median(np.abs(m.errors)) < 0.006
    assert abs(m.scale_error) < 0.005


def test_outline_settings_follow_the_masks():
    seg = outline_config(VideoConfig())
    given = outline_config(VideoConfig(masks_dir="maps"))
    assert seg.bleed_px == 3.0 and given.bleed_px is None
    assert outline_config(VideoConfig(mask_bleed_px=5.0)).bleed_px == 5.0
    assert outline_config(VideoConfig(masks_dir="maps", mask_bleed_px=5.0)).bleed_px == 5.0
    assert seg.misfit_ref_px == 0.7 and given.misfit_ref_px == VideoConfig().outline.misfit_ref_px


def test_a_fruit_found_twice_is_counted_once():
    from pomona.records import make_record

    def rec(x, views, std=0.004):
        return make_record(
            center=np.array([x, 0.0, 1.5]), center_std=np.full(3, 0.002), diameter=0.08,
            diameter_std=std, method="outline", score=1.0, views=views, reference="world",
        )  # fmt: skip

    # 0 and 1: one fruit as two tracks (centres 10 mm apart); 2 touches 0 (80 mm apart).
    records = [rec(0.0, 5), rec(0.01, 9), rec(0.08, 4), rec(0.011, 9, std=0.002)]
    tracks = ["a", "b", "c", "d"]
    out, kept, n = drop_duplicates(records, tracks, 0.6)
    assert n == 2 and kept == ["c", "d"]  # the best-seen one of the three stays, and the neighbour
    assert [r.id for r in out] == [1, 2] and [r.track for r in out] == [1, 2]
    assert drop_duplicates(records, tracks, 0.0)[2] == 0
    with pytest.raises(InputError, match="duplicate_frac"):
        VideoConfig(duplicate_frac=1.5)


def _snap_three(monkeypatch, cfg):
    """snapped_sizes on three 80 mm fruits (std 4 mm) whose snapped fits failed, came out 4 mm
    larger (within the snap's reach) and 20 mm smaller (beyond it: another solution)."""
    from types import SimpleNamespace

    import pomona.pipelines.video as pv
    from pomona.records import make_record
    from pomona.video.associate import FruitTrack

    # one view 1.5 m in front of the fruits, f = 500 px: 3 mm a pixel, so the snap's 2 px
    # search moves a radius by 6 mm at most (a diameter by 12 mm)
    inst = SimpleNamespace(score=0.9, label="fruit")
    view = SimpleNamespace(
        cam_from_world=np.hstack([np.eye(3), [[0.0], [0.0], [1.5]]]),
        intrinsics=SimpleNamespace(fx=500.0),
        instances=[inst] * 3,
        name="k0",
    )
    tracks = [FruitTrack(members=((0, i),), center=np.zeros(3), radius=0.04) for i in range(3)]

    def rec(k):
        return make_record(
            center=np.zeros(3), center_std=np.full(3, 0.002), diameter=0.08, diameter_std=0.004,
            method="outline", score=0.9, id=k + 1, views=3, reference="world",
        )  # fmt: skip

    records = [rec(k) for k in range(3)]

    def fit(d):
        sphere = SimpleNamespace(
            center=np.full(3, 0.001), diameter=d, n_points=0, n_boundary_px=50, n_views=3
        )
        return sphere, 0.003, np.full(3, 0.001)

    monkeypatch.setattr(pv, "_fit_tracks", lambda *a, **k: [None, fit(0.084), fit(0.06)])
    return pv.snapped_sizes(records, tracks, [view], tuple(tracks), None, cfg, True, {})


def test_the_snap_only_resizes_fruits_within_its_reach(monkeypatch):
    out, n_kept = _snap_three(monkeypatch, VideoConfig())
    assert n_kept == 2 and [r.id for r in out] == [1, 2, 3]
    assert [r.diameter for r in out] == pytest.approx([0.08, 0.084, 0.08])
    assert out[1].diameter_std == pytest.approx(0.003) and out[2].diameter_std == 0.004


def _records_mm(diameters_mm, std=0.004):
    from pomona.records import make_record

    kw = dict(center_std=np.full(3, 0.002), method="outline", score=0.9, reference="world")
    return [
        make_record(
            center=np.array([0.1 * k, 0.0, 1.5]),
            diameter=d / 1000,
            diameter_std=std,
            id=k + 1,
            **kw,
        )
        for k, d in enumerate(diameters_mm)
    ]


def test_a_size_far_from_the_runs_others_states_a_wider_std():
    """A diameter beyond one spread (1.4826 MAD) of the run's median takes the excess in
    quadrature; sizes, count and order stay; too few fruits or None: unchanged."""
    from pomona.pipelines.video import size_outlier_doubt
    from pomona.records import size_confidence

    mm = [70, 72, 74, 75, 76, 78, 80, 81, 110, 50]
    out = size_outlier_doubt(_records_mm(mm), VideoConfig())
    mid = np.median(mm)  # 75.5 mm
    spread = 1.4826 * np.median(np.abs(np.array(mm) - mid))
    assert 5.5 < spread < 6.5  # 5.9 mm
    excess = np.maximum(np.abs(np.array(mm) - mid) - spread, 0) / 1000
    assert [r.diameter for r in out] == pytest.approx([d / 1000 for d in mm])
    assert [r.id for r in out] == list(range(1, 11))
    assert [r.diameter_std for r in out] == pytest.approx(np.hypot(0.004, excess))
    assert out[8].diameter_std > 0.025 and out[9].diameter_std > 0.015  # 110 and 50 mm
    assert out[4].diameter_std == 0.004  # 76 mm: within one spread
    assert out[8].confidence == pytest.approx(size_confidence(out[8].diameter_std, 0.11))
    few = _records_mm([*mm[:5], 110])
    assert size_outlier_doubt(few, VideoConfig()) is few
    plain = _records_mm(mm)
    assert size_outlier_doubt(plain, VideoConfig(outlier_spreads=None)) is plain
    with pytest.raises(InputError, match="outlier_spreads"):
        VideoConfig(outlier_spreads=-1.0)


@pytest.mark.parametrize("masks_dir", [None, "maps"])
def test_find_fruits_widens_the_outliers_stds_of_a_segmenters_masks(monkeypatch, masks_dir):
    # three fruits: 80, 84, 80 mm; median 80, spread 0: the 84 mm one takes 4 mm, with a
    # segmenter's masks only (given instance maps are exact)
    import pomona.pipelines.video as pv

    records = _records_mm([80, 84, 80])
    monkeypatch.setattr(pv, "point_observations", lambda *a: None)
    monkeypatch.setattr(pv, "associate", lambda *a: ("t",) * 3)
    monkeypatch.setattr(pv, "measure_tracks", lambda *a: (records, ["t"] * 3, 0))
    cfg = VideoConfig(
        resplit=None, circle_split=None, outlier_min_fruits=3, masks_dir=masks_dir, unsized_views=0
    )
    world = SimpleNamespace(points=None)
    out = pv.find_fruits(world, [], [], None, cfg, True)[2]
    assert [r.diameter for r in out] == pytest.approx([0.08, 0.084, 0.08])
    widened = np.hypot(0.004, 0.004) if masks_dir is None else 0.004
    assert [r.diameter_std for r in out] == pytest.approx([0.004, widened, 0.004])


def test_association_settings_follow_the_masks():
    from pomona.pipelines.video import associate_config

    given = VideoConfig().associate.containment
    assert associate_config(VideoConfig()).containment == 0.8
    assert associate_config(VideoConfig(masks_dir="maps")).containment == given
    assert associate_config(VideoConfig(mask_containment=0.6)).containment == 0.6
    assert associate_config(VideoConfig(masks_dir="maps", mask_containment=0.6)).containment == 0.6


@pytest.mark.parametrize("aspect, widened", [(1.3, True), (0.85, False)])
def test_spheroid_doubt_widens_a_tall_fruits_std_after_the_cut(monkeypatch, aspect, widened):
    """A tall spheroid's stated std takes the gap to the sphere model's diameter in quadrature
    (only after the max_relative_std cut: a fruit sized without it stays sized)."""
    from types import SimpleNamespace

    import pomona.pipelines.video as pv

    fit = SimpleNamespace(
        diameter=0.064,
        diameter_std=0.003,
        center_std=np.full(3, 0.002),
        aspect=aspect,
        sphere_radius=0.036,
        center=np.zeros(3),
    )
    monkeypatch.setattr(pv, "outline_observations", lambda *a: [])
    monkeypatch.setattr(pv, "_track_points", lambda *a: (None, None))
    monkeypatch.setattr(pv, "fit_outline_sphere", lambda *a, **k: fit)
    cfg = VideoConfig(max_relative_std=0.05)
    outline = outline_config(cfg)
    args = (None, [], (), None, cfg, outline, 0.0, (0.03, 0.14), None)
    _, d_std, _ = pv._fit_sized(*args)
    gap = 2 * 0.036 * outline.sphere_bias - 0.064
    assert d_std == pytest.approx(np.hypot(0.003, gap) if widened else 0.003)
    if widened:
        assert d_std > 0.05 * 0.064  # over the cut, yet still sized
    _, plain, _ = pv._fit_sized(
        *args[:4], VideoConfig(spheroid_doubt=False, max_relative_std=0.05), *args[5:]
    )
    assert plain == pytest.approx(0.003)


# --- dense points in the fruit fit: two exact spheres seen on an arc ---------------------------
_FRUITS = ((np.array([-0.05, 0.0, 0.6]), 0.035), (np.array([0.055, 0.01, 0.62]), 0.03))


def _sphere_views():
    """Six 320x240 views on a 40-degree arc round two spheres (exact silhouettes), each view's
    instances in fruit order, and per view the front-surface points of each fruit under its
    mask (every 3rd pixel, world metres)."""
    from pomona.camera import CameraIntrinsics
    from pomona.segment2d import Instance
    from pomona.video.associate import View

    cam = CameraIntrinsics(320, 240, 400.0, 400.0, 159.5, 119.5)
    u, v = np.meshgrid(np.arange(320.0), np.arange(240.0))
    rays = np.stack([(u - cam.cx) / cam.fx, (v - cam.cy) / cam.fy, np.ones_like(u)], -1)
    rays /= np.linalg.norm(rays, axis=-1, keepdims=True)
    views, surface = [], []
    for a in np.radians(np.linspace(-20, 20, 6)):
        r = np.array([[np.cos(a), 0, -np.sin(a)], [0, 1, 0], [np.sin(a), 0, np.cos(a)]])
        eye = np.array([0.0, 0.0, 0.61]) - 0.6 * r[2]  # looking at the pair from 0.6 m
        pose = np.hstack([r, (-r @ eye)[:, None]])
        insts, pts = [], []
        for c, rad in _FRUITS:
            cc = r @ c + pose[:, 3]
            along = rays @ cc
            miss2 = (cc @ cc) - along**2
            m = miss2 < rad**2
            insts.append(Instance.from_mask(m, 1.0))
            t = along[m] - np.sqrt(rad**2 - miss2[m])  # the nearer intersection
            xc = rays[m] * t[:, None]
            pts.append(((xc - pose[:, 3]) @ r)[::3])
        views.append(View(f"v{len(views)}", pose, cam, tuple(insts)))
        surface.append(pts)
    return views, surface


def _cloud(views, surface, order, offset=0.0, sigma=1e-3, seed=0):
    """A fused cloud of the fruits' points labelled ``(view, id)`` with the ids of the fruits
    numbered in ``order`` (the masks the cloud was matched under), each point moved ``offset``
    metres along its fruit's normal and by Gaussian noise of ``sigma``."""
    from pomona.video.dense import FruitCloud

    rng = np.random.default_rng(seed)
    pts, labels = [], []
    for vi, per_fruit in enumerate(surface):
        for k, p in enumerate(per_fruit):
            n = (p - _FRUITS[k][0]) / _FRUITS[k][1]
            pts.append(p + n * (offset + sigma * rng.standard_normal((len(p), 1))))
            labels.append(np.tile([vi, order.index(k) + 1], (len(p), 1)))
    p = np.concatenate(pts)
    return FruitCloud(p, np.full(len(p), sigma), np.concatenate(labels).astype(np.int32),
                      np.full(len(p), 3, np.int32))  # fmt: skip


def _sized(views, cloud):
    from pomona.pipelines.video import measure_tracks
    from pomona.video.associate import FruitTrack
    from pomona.video.dense import DenseConfig

    tracks = tuple(
        FruitTrack(tuple((v, k) for v in range(len(views))), c, rad)
        for k, (c, rad) in enumerate(_FRUITS)
    )
    cfg = VideoConfig(masks_dir="given", dense=DenseConfig(), fit_threads=1)
    records, _, n_out = measure_tracks(views, tracks, cloud, cfg, metric=True)
    return records, n_out


def test_dense_points_follow_the_instances_as_cut_now():
    """The cloud's instance ids name the masks it was matched under; the circle split and the
    resplit renumber a view's instances afterwards. A fruit's points are the ones inside its
    instances as they are now, so both fruits are sized to a millimetre (another fruit's points,
    10 cm off, drove the fit to the size bound: the fruit was lost)."""
    views, surface = _sphere_views()
    records, n_out = _sized(views, _cloud(views, surface, order=[1, 0]))  # ids swapped since
    assert n_out == 0 and len(records) == 2
    for rec, (_, rad) in zip(records, _FRUITS, strict=True):
        assert rec.method == "outline+points"
        assert rec.diameter == pytest.approx(2 * rad, abs=1e-3)


def test_dense_points_that_disagree_never_remove_or_resize_a_fruit():
    """Points 12 mm inside each fruit (a neighbour's surface, SGBM's pull inside the outline):
    the outlines establish the fruit and its size; such points neither drop it nor shrink it."""
    views, surface = _sphere_views()
    plain, _ = _sized(views, None)
    records, n_out = _sized(views, _cloud(views, surface, order=[0, 1], offset=-0.012))
    assert n_out == 0 and len(records) == 2
    for rec, ref in zip(records, plain, strict=True):
        assert rec.diameter == pytest.approx(ref.diameter, abs=0.5e-3)
        assert rec.diameter_std <= ref.diameter_std + 1e-9
