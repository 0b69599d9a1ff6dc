"""Azure Kinect recordings in: ``pomona.io.azure`` and ``pomona rgbd REC.mkv``.

The recordings are synthetic scenes seen by a made-up device (``azure_mkv``: Brown-Conrady lenses,
a 32 mm baseline, the SDK's file layout); the truth is the scene rendered by the colour camera as
a pinhole, which the extraction must reproduce: the colour image undistorted, the depth
registered to it.
"""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

import pomona.synth.k4a as A
from pomona.cli.main import main
from pomona.errors import InputError
from pomona.io.azure import extract_recording, parse_calibration
from pomona.io.rgbd import read_rgbd_sequence
from pomona.registration import LensCamera, _project, depth_rays, depth_to_color
from pomona.synth.scene import SceneConfig, make_scene, rgbd_camera_poses
from registration_checks import area8, check_registered

CAL = A.calibration_json()


@pytest.fixture(scope="module")
def frame():
    scene = make_scene(SceneConfig(n_fruits=18, n_leaves=200), seed=3)
    pose = rgbd_camera_poses(scene, 1, (1.0,), rng=1)[0]
    return A.capture(scene, pose, CAL)


@pytest.fixture(scope="module")
def recording(frame, tmp_path_factory):
    path = tmp_path_factory.mktemp("azure") / "rec.mkv"
    A.write_mkv(path, [frame, frame, frame], CAL)
    return path


def test_the_recording_is_matroska_ffmpeg_reads(recording):
    """The test files are real Matroska: OpenCV's FFmpeg opens them and decodes the colour."""
    cap = cv2.VideoCapture(str(recording), cv2.CAP_FFMPEG)
    ok, img = cap.read()
    assert cap.isOpened() and ok
    assert img.shape == (720, 1280, 3)


def test_calibration_in_the_recorded_modes():
    d, c = parse_calibration(json.dumps(CAL), (640, 576), (1280, 720))
    # normalised on the sensor, 0-cornered -> pixels in the mode's crop, 0-centred
    assert c.matrix[0, 0] == pytest.approx(0.4935 * 1280)
    assert c.matrix[1, 1] == pytest.approx(0.658 * 960)
    assert c.matrix[0, 2] == pytest.approx(0.5005 * 1280 - 0.5)
    assert c.matrix[1, 2] == pytest.approx(0.5012 * 960 - 120 - 0.5)
    assert d.matrix[0, 2] == pytest.approx(0.502 * 1024 - 192 - 0.5)
    assert d.matrix[1, 2] == pytest.approx(0.505 * 1024 - 180 - 0.5)
    # OpenCV's order k1, k2, p1, p2, k3, k4, k5, k6 (the file's: ..., p2, p1)
    np.testing.assert_allclose(d.distortion, [0.45, -0.05, -4e-5, 2e-5, 0.0, 0.78, 0.05, 0.0])
    binned, c1080 = parse_calibration(json.dumps(CAL), (320, 288), (1920, 1080))
    assert binned.matrix[0, 0] == pytest.approx(0.492 * 512)
    assert binned.matrix[0, 2] == pytest.approx(0.502 * 512 - 96 - 0.5)
    assert c1080.matrix[1, 2] == pytest.approx(0.5012 * 1440 - 180 - 0.5)
    r, t = depth_to_color(d, c)
    np.testing.assert_allclose(r, c.rotation)
    np.testing.assert_allclose(t, [-0.032, 0, 0])


def test_calibration_errors():
    with pytest.raises(InputError, match="no mode"):
        parse_calibration(json.dumps(CAL), (600, 500), (1280, 720))
    with pytest.raises(InputError, match="not JSON"):
        parse_calibration(b"{oops", (640, 576), (1280, 720))
    with pytest.raises(InputError, match="no color camera"):
        bad = json.loads(json.dumps(CAL))
        bad["CalibrationInformation"]["Cameras"].pop(1)
        parse_calibration(json.dumps(bad), (640, 576), (1280, 720))
    with pytest.raises(InputError, match="lens model"):
        bad = json.loads(json.dumps(CAL))
        bad["CalibrationInformation"]["Cameras"][0]["Intrinsics"]["ModelType"] = "Theta"
        parse_calibration(json.dumps(bad), (640, 576), (1280, 720))


def test_extraction_registers_depth_and_undistorts_colour(frame, recording, tmp_path):
    rec = extract_recording(recording, tmp_path / "seq")
    assert rec.names == ("frame_000000", "frame_000001", "frame_000002")
    assert (rec.written, rec.reused, rec.depth_scale) == (3, 0, 1000.0)
    ref = next(iter(read_rgbd_sequence(tmp_path / "seq"))).load()
    assert ref.intrinsics == A.colour_camera(CAL)
    check_registered(ref, frame, *parse_calibration(json.dumps(CAL), A.DEPTH_SIZE, A.COLOR_SIZE))
    # A rerun reuses the frames; every other one, at most one.
    again = extract_recording(recording, tmp_path / "seq", every=2, max_frames=1)
    assert again.names == ("frame_000000",) and (again.written, again.reused) == (0, 1)


def test_colour_formats_unpaired_frames_and_trailing_calibration(frame, tmp_path):
    ref = None
    for fmt in ("BGRA", "NV12"):
        path = tmp_path / f"{fmt}.mkv"
        A.write_mkv(
            path, [frame, frame, frame], CAL, color_format=fmt, drop_depth=(1,), header_last=True
        )
        rec = extract_recording(path, tmp_path / fmt)
        # the capture without its depth frame is passed over
        assert rec.names == ("frame_000000", "frame_000001")
        img = next(iter(read_rgbd_sequence(tmp_path / fmt))).load().color
        ref = img if ref is None else ref
        assert np.abs(area8(img) - area8(frame.color_true))[18:72, 32:128].mean() < 1.5


def test_bad_recordings_are_clear_errors(frame, tmp_path):
    with pytest.raises(InputError, match="does not exist"):
        extract_recording(tmp_path / "none.mkv", tmp_path / "o")
    junk = tmp_path / "junk.mkv"
    junk.write_bytes(b"not a matroska file at all" * 10)
    with pytest.raises(InputError):
        extract_recording(junk, tmp_path / "o")
    colour_only = tmp_path / "colour.mkv"
    A.write_mkv(colour_only, [frame], CAL, with_depth=False)
    with pytest.raises(InputError, match="no DEPTH track"):
        extract_recording(colour_only, tmp_path / "o")
    # A recording cut short keeps the frames before the damage.
    cut = tmp_path / "cut.mkv"
    A.write_mkv(cut, [frame, frame, frame], CAL)
    data = cut.read_bytes()
    cut.write_bytes(data[: int(len(data) * 0.8)])
    assert 1 <= len(extract_recording(cut, tmp_path / "cut").names) < 3
    cut.write_bytes(data[: int(len(data) * 0.2)])
    with pytest.raises(InputError, match="damaged or cut short"):
        extract_recording(cut, tmp_path / "cut2")
    uncalibrated = tmp_path / "nocal.mkv"
    A.write_mkv(uncalibrated, [frame], None)
    with pytest.raises(InputError, match="calibration"):
        extract_recording(uncalibrated, tmp_path / "o")


def test_pomona_rgbd_on_a_recording_sizes_the_fruits(frame, recording, tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["rgbd", str(recording), "--out", str(out), "--max-frames", "1", "--quiet"]) == 0
    fruits = json.loads((out / "fruits.json").read_text())["fruits"]
    truth = [f for f in frame.truth.fruits if f.visible_fraction > 0.6 and f.center_cam[2] < 2.5]
    # Fruits in the depth camera's view: each found within 15 mm, sized to a few mm.
    matched, errs = 0, []
    for f in truth:
        near = [e for e in fruits if np.linalg.norm(np.array(e["center_m"]) - f.center_cam) < 0.015]
        if near:
            matched += 1
            errs.append(near[0]["diameter_mm"] - f.diameter_m * 1000)
    assert matched >= 0.6 * len(truth) and matched >= 4
    assert np.median(np.abs(errs)) < 3.0
    assert main(["rgbd", str(recording), "--out", str(out), "--intrinsics", "kinect_v2"]) != 0
    assert "drop --intrinsics" in capsys.readouterr().err


def test_lens_projection_is_opencvs():
    k = np.array([[504.0, 0, 321.5], [0, 504.0, 336.6], [0, 0, 1]])
    dist = np.array([0.45, -0.05, -4e-5, 2e-5, 0.01, 0.78, 0.05, 0.002])
    cam = LensCamera(k, dist, 640, 576, 1.74, np.eye(3), np.zeros(3))
    xy = np.random.default_rng(0).uniform(-1.2, 1.2, (500, 2))
    ref = cv2.projectPoints(np.c_[xy, np.ones(500)], np.zeros(3), np.zeros(3), k, dist)[0][:, 0]
    np.testing.assert_allclose(_project(xy, cam), ref, atol=1e-9)
    # depth_rays inverts it wherever the lens model holds
    rays = depth_rays(cam)
    ok = np.isfinite(rays[..., 0])
    assert ok.mean() > 0.9
    u, v = np.meshgrid(np.arange(640.0), np.arange(576.0))
    back = _project(rays[ok], cam)
    np.testing.assert_allclose(back, np.c_[u[ok], v[ok]], atol=0.01)


def test_pomona_synth_azure_then_rgbd_then_evaluate(tmp_path, capsys):
    """The try-it-without-a-device path: a synthetic recording with the Azure Kinect's noise,
    its truth, the road on it and the evaluation."""
    rec, run = tmp_path / "rec", tmp_path / "run"
    argv = ["synth", "azure", "--out", str(rec), "--frames", "1", "--fruits", "10"]
    assert main([*argv, "--leaves", "80", "--cultivars", "red", "--distance", "1.0"]) == 0
    truth = json.loads((rec / "truth.json").read_text())
    assert [f["name"] for f in truth["frames"]] == ["frame_000000"]
    assert main(["rgbd", str(rec / "recording.mkv"), "--out", str(run), "--quiet"]) == 0
    assert main(["evaluate", str(run), "--truth", str(rec / "truth.json")]) == 0
    ev = json.loads((run / "evaluation.json").read_text())["overall"]
    assert ev["f1"] > 0.7
    assert ev["radius_rmse_mm"] < 2.5 and ev["center_mae_mm"] < 4.0
