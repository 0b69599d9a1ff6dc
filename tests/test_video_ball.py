"""pomona.video.ball: the reference ball's detection, its sphere in model units and the metric
scale it gives, on rendered views (a ball drawn into a synthetic tree) with known poses."""

import functools
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest

from exact_sfm import exact_reconstruction
from pomona.errors import InputError
from pomona.io.rgbd import read_color, write_color_png
from pomona.segment2d import Instance
from pomona.synth.ball import draw_ball, place_ball
from pomona.synth.render import get_lighting, render
from pomona.synth.scene import SceneConfig, make_scene
from pomona.synth.sensors import simulate_color
from pomona.synth.views import PHONE_SENSOR, arc_poses, phone_intrinsics
from pomona.video.ball import (
    BallConfig,
    ball_scale,
    detect_ball,
    instances_without_ball,
)
from pomona.video.result import Keyframes
from pomona.video.scale import ScaleConfig, ScaleResult, combine_scales
from pomona.video.sfm import Reconstruction

BALL_M = 0.067
S0 = 2.7  # model units per metre of the fake SfM model


@functools.cache
def _scene(seed: int = 3, n_views: int = 6):
    """Views of a tree with and without a reference ball: (images with, images without, poses,
    intrinsics, ball, true ball masks)."""
    scene = make_scene(SceneConfig(n_fruits=12, n_leaves=250), seed=seed)
    intr = phone_intrinsics(640, 360)
    light = get_lighting("cloudy")
    ball = place_ball(scene, BALL_M)
    poses = arc_poses(scene, n_views, rng=seed + 1000)
    with_ball, without, masks = {}, {}, {}
    for i, p in enumerate(poses):
        r = render(scene, intr, p, light)
        rb = draw_ball(r, ball, light)
        name = f"v{i:02d}.png"
        without[name] = simulate_color(r, PHONE_SENSOR, i, exposure=light.exposure)
        with_ball[name] = simulate_color(rb, PHONE_SENSOR, i, exposure=light.exposure)
        masks[name] = (rb.depth < r.depth - 1e-4) | ((r.depth == 0) & (rb.depth > 0))
    return with_ball, without, dict(zip(with_ball, poses, strict=True)), intr, ball, masks


def _rec(poses: dict, intr, s0: float = S0) -> Reconstruction:
    """An SfM model without errors: the true poses in units of ``1 / s0`` metres, turned."""
    R0 = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    cams = {}
    for n, wfc in poses.items():
        cfw = np.linalg.inv(wfc)
        R = cfw[:3, :3] @ R0.T
        cams[n] = np.concatenate([R, s0 * cfw[:3, 3:]], axis=1)
    return exact_reconstruction(cams, intr)


@pytest.fixture(scope="module")
def views():  # six 640x360 renders: ~10 s
    return _scene()


@pytest.mark.slow
def test_ball_scale_from_exact_poses(views):
    """Scale within 0.3 % (measured 0.07 %; the cracks of the colour mask instead of the
    sub-pixel outline: 1.3 % off), the stated std holding it within 3 std."""
    images, _, poses, intr, ball, _ = views
    cfg = BallConfig(diameter_m=BALL_M)
    dets = {n: detect_ball(im, cfg) for n, im in images.items()}
    assert all(len(d) == 1 for d in dets.values())
    res, fit = ball_scale(_rec(poses, intr), dets, cfg)
    assert res.source == "ball" and res.warning is None
    err = res.metres_per_unit * S0 - 1
    assert abs(err) < 0.003, err
    assert abs(err) < 3 * res.relative_std + 5e-4
    assert len(fit.views) == len(images)
    R0 = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    centre = R0.T @ fit.center / S0
    assert np.linalg.norm(centre - ball.center_world) < 1e-3  # measured 0.1 mm
    js = res.to_json()
    assert js["method"] == "ball" and js["ball"]["diameter_mm"] == pytest.approx(67.0)
    assert len(js["ball"]["keyframes"]) == len(images)


@pytest.mark.slow
def test_ball_outline_is_subpixel(views):
    """The outline points lie on the true ball mask's edge: the median radius from the true
    disc's centre within 0.25 px of the true mask's equivalent radius."""
    images, _, _, _, _, masks = views
    for n in list(images)[::3]:
        (d,) = detect_ball(images[n])
        v, u = np.nonzero(masks[n])
        c = np.array([u.mean(), v.mean()])
        r_true = np.sqrt(masks[n].sum() / np.pi)
        r = np.median(np.linalg.norm(d.edge_px - c, axis=1))
        assert abs(r - r_true) < 0.25, (n, r, r_true)


@pytest.mark.slow
def test_no_ball_in_view_is_said(views, tmp_path):
    """``--ball-mm`` with no ball in the keyframes: no scale, a warning that says so (through
    the pipeline's scale step), never a guess; the tree alone gives no ball candidate."""
    from pomona.pipelines.video import find_scale

    _, images, poses, intr, _, _ = views
    assert all(detect_ball(im) == () for im in images.values())
    for n, im in images.items():
        write_color_png(tmp_path / n, im)
    files = tuple(images)
    kf = Keyframes(
        tuple(Path(f).stem for f in files),
        tuple(range(len(files))),
        tmp_path,
        files,
        len(files),
        {},
        tuple("" for _ in files),
    )
    res, _ = find_scale(_rec(poses, intr), kf, ScaleConfig(), BallConfig(diameter_m=BALL_M))
    assert res.source == "none" and res.world_from_model is None
    assert "reference ball" in res.warning and "not found" in res.warning
    assert "model units" in res.warning


def _marker_result(scale: float, std: float) -> ScaleResult:
    T = np.eye(4)
    T[:3, :3] *= scale
    return ScaleResult("markers", scale, std, std / scale, (0, 1), world_from_model=T)


def test_markers_and_ball_combined_and_disagreeing():
    ball = ScaleResult("ball", 0.5, 0.001, 0.002, world_from_model=np.eye(4) * 0.5)
    same = combine_scales(_marker_result(0.501, 0.002), ball)
    assert same.source == "markers+ball" and same.warning is None
    assert same.metres_per_unit == pytest.approx((0.5 / 1e-6 + 0.501 / 4e-6) / (1e6 + 2.5e5))
    assert same.std < 0.001 and same.world_from_model[0, 0] == pytest.approx(same.metres_per_unit)
    assert set(same.to_json()["components"]) == {"markers", "ball"}
    apart = combine_scales(_marker_result(0.52, 0.002), ball)
    assert "disagree" in apart.warning and "std apart" in apart.warning
    no_std = combine_scales(_marker_result(0.52, 0.002), replace(ball, std=float("nan")))
    assert no_std.metres_per_unit == 0.52 and "no uncertainty" in no_std.warning
    alone = combine_scales(_marker_result(0.52, 0.002), ScaleResult("none"))
    assert alone.source == "markers" and alone.metres_per_unit == 0.52


def test_markers_asked_for_but_not_found_are_said_beside_the_balls_scale(tmp_path):
    """Markers of a given side that no keyframe shows: the ball's scale, and a warning that
    names the markers' failure (without the "model units" line, which would be false); markers
    not asked for: the ball's scale and no warning."""
    from pomona.video.scale import marker_scale

    ball = ScaleResult("ball", 0.5, 0.001, 0.002, world_from_model=np.eye(4) * 0.5)
    rec = _rec({}, phone_intrinsics(640, 360))
    failed = marker_scale(rec, {}, ScaleConfig(marker_side_m=0.1))
    assert failed.metres_per_unit is None and "model units" in failed.warning
    res = combine_scales(failed, ball)
    assert res.source == "ball" and res.metres_per_unit == 0.5
    assert "the markers gave no scale" in res.warning and "model units" not in res.warning
    quiet = combine_scales(marker_scale(rec, {}, ScaleConfig(marker_side_m=None)), ball)
    assert quiet.source == "ball" and quiet.warning is None


@pytest.mark.slow
def test_the_ball_is_no_fruit(views):
    """A segmenter's instance on the ball is set aside; a fruit's is kept."""
    images, _, poses, intr, _, masks = views
    cfg = BallConfig(diameter_m=BALL_M)
    rec = _rec(poses, intr)
    res, _ = ball_scale(rec, {n: detect_ball(im, cfg) for n, im in images.items()}, cfg)
    files = tuple(images)
    names = tuple(Path(f).stem for f in files)
    kf = Keyframes(names, tuple(range(len(files))), Path("."), files, len(files), {}, ())
    fruit = np.zeros_like(masks[files[0]])
    fruit[10:30, 10:30] = True
    inst = {
        n: (Instance.from_mask(masks[f], 0.9), Instance.from_mask(fruit, 0.9))
        for n, f in zip(names, files, strict=True)
    }
    out = instances_without_ball(inst, rec, kf, res)
    assert all(len(v) == 1 and v[0].mask[20, 20] for v in out.values())


def test_ball_config_errors():
    with pytest.raises(InputError, match="ball diameter"):
        BallConfig(diameter_m=5.0)
    with pytest.raises(InputError, match="unknown ball colour"):
        BallConfig(color="orange")
    with pytest.raises(InputError, match="uint8"):
        detect_ball(np.zeros((10, 10, 3), np.float32))


@pytest.mark.parametrize(
    "flags, match",
    [
        (["--ball-mm", "-5"], "--ball-mm must be positive"),
        (["--ball-mm", "0"], "--ball-mm must be positive"),
        (["--ball-mm", "2000"], "within 10-1000 mm, got 2000 mm"),
        (["--ball-mm", "60", "--ball-color", "pink"], "unknown ball colour 'pink'"),
    ],
)
def test_video_ball_flags_are_clear_errors(flags, match):
    from pomona.cli.main import build_parser
    from pomona.cli.video import config_from_args

    args = build_parser().parse_args(["video", "v.mp4", "--out", "o", *flags])
    with pytest.raises(InputError, match=match):
        config_from_args(args)


def test_synth_video_ball_flag_is_a_clear_error(tmp_path, capsys):
    from pomona.cli.main import main

    assert main(["synth", "video", "--out", str(tmp_path / "v"), "--ball-mm", "0"]) == 2
    assert "ball_diameter_m must be within" in capsys.readouterr().err


def test_synth_video_places_the_ball(tmp_path):
    """``synth video --ball-mm``: the ball in truth.json, drawn where it projects, no fruit id
    under it, and no marker boards with ``n_markers=0``."""
    from pomona.synth.video import VideoSpec, write_video_dataset

    spec = VideoSpec(
        seconds=0.2,
        fps=10,
        seed=4,
        resolution=(320, 180),
        n_fruits=6,
        n_leaves=80,
        n_markers=0,
        arc_deg=2.0,
        blur_share=0.0,
        ball_diameter_m=0.08,
    )
    truth = write_video_dataset(tmp_path, spec)
    assert truth["markers"] == [] and truth["ball"]["diameter_mm"] == pytest.approx(80.0)
    intr = phone_intrinsics(320, 180)
    c = np.array(truth["ball"]["center_world"])
    for fr in truth["frames"]:
        cam = np.linalg.inv(np.array(fr["world_from_cam"]))
        uv = intr.project(c @ cam[:3, :3].T + cam[:3, 3])[0]
        image = read_color(tmp_path / fr["image"])
        (d,) = detect_ball(image)
        assert np.linalg.norm(d.center_px - uv) < 1.0
        ids = cv2.imread(str(tmp_path / fr["instances"]), cv2.IMREAD_UNCHANGED)
        assert not ids[round(uv[1]), round(uv[0])]
