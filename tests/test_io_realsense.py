"""RealSense recordings in: ``extract_recording`` and ``pomona rgbd REC.db3``.

The recordings are made here by the SDK itself: a ``pyrealsense2.software_device`` with a depth
and a colour sensor, recorded by ``rs.recorder`` (the Viewer's recorder), so the files are what the
SDK writes and reads. The SDK's frame syncer may leave the first frame set unpaired on playback
(it locks onto the streams with it), so each recording starts with a copy of its first frame as
frame 0 and the frames under test are 1..n. Needs pyrealsense2 (the ``realsense`` extra; on Linux
the libusb-1.0-0 system library); skipped without it.
"""

from __future__ import annotations

import json
import shutil
import time
from pathlib import Path

import numpy as np
import pytest

rs = pytest.importorskip("pyrealsense2")

from pomona.camera import CameraIntrinsics  # noqa: E402
from pomona.cli.main import main  # noqa: E402
from pomona.errors import InputError  # noqa: E402
from pomona.io.realsense import extract_recording  # noqa: E402
from pomona.io.rgbd import read_rgbd_sequence  # noqa: E402

CAM = CameraIntrinsics(width=160, height=120, fx=150.0, fy=150.0, cx=79.5, cy=59.5)


def _rs_intrinsics(cam: CameraIntrinsics):
    i = rs.intrinsics()
    i.width, i.height = cam.width, cam.height
    i.ppx, i.ppy, i.fx, i.fy = cam.cx, cam.cy, cam.fx, cam.fy
    i.model = rs.distortion.none
    i.coeffs = [0.0] * 5
    return i


def record(path: Path, frames, cam, depth_cam=None, translation=(0.0, 0.0, 0.0), units=0.001):
    """Record ``frames`` [(colour (H, W, 3) uint8 RGB, raw depth (h, w) uint16)] to ``path``
    (.db3) as frames 1..n, after a copy of the first as frame 0, as a RealSense camera would:
    colour by ``cam``, depth by ``depth_cam`` (default the same) at ``translation`` metres from
    the colour camera, depth in ``units`` metres."""
    depth_cam = depth_cam or cam
    dev = rs.software_device()
    d_sensor, c_sensor = dev.add_sensor("Depth"), dev.add_sensor("Color")

    def stream(kind, uid, c, bpp, fmt):
        s = rs.video_stream()
        s.type, s.index, s.uid, s.fps, s.bpp, s.fmt = kind, 0, uid, 30, bpp, fmt
        s.width, s.height, s.intrinsics = c.width, c.height, _rs_intrinsics(c)
        return s

    d_prof = d_sensor.add_video_stream(stream(rs.stream.depth, 0, depth_cam, 2, rs.format.z16))
    c_prof = c_sensor.add_video_stream(stream(rs.stream.color, 1, cam, 3, rs.format.rgb8))
    d_sensor.add_read_only_option(rs.option.depth_units, units)
    ext = rs.extrinsics()
    ext.rotation = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
    ext.translation = list(translation)
    d_prof.register_extrinsics_to(c_prof, ext)
    dev.create_matcher(rs.matchers.default)
    recorder = rs.recorder(str(path), dev)
    queue = rs.frame_queue(2 * len(frames) + 4)
    d_sensor.open(d_prof)
    c_sensor.open(c_prof)
    d_sensor.start(queue)
    c_sensor.start(queue)
    for k, (rgb, raw) in enumerate([frames[0], *frames]):
        for sensor, prof, arr, bpp in ((d_sensor, d_prof, raw, 2), (c_sensor, c_prof, rgb, 3)):
            f = rs.software_video_frame()
            f.pixels = np.ascontiguousarray(arr)
            f.bpp, f.stride = bpp, arr.shape[1] * bpp
            f.timestamp, f.domain = k * 1000 / 30, rs.timestamp_domain.hardware_clock
            f.frame_number, f.profile = k, prof.as_video_stream_profile()
            sensor.on_video_frame(f)
        time.sleep(0.04)  # at a camera's pace: the file holds the frames in time order
    for sensor in (d_sensor, c_sensor):
        sensor.stop()
        sensor.close()
    del recorder  # closes the file


def _disc_frame(depth_mm=1000, background_mm=1500):
    yy, xx = np.mgrid[: CAM.height, : CAM.width]
    disc = (xx - 80) ** 2 + (yy - 60) ** 2 < 20**2
    depth = np.full((CAM.height, CAM.width), background_mm, np.uint16)
    depth[disc] = depth_mm
    rgb = np.zeros((CAM.height, CAM.width, 3), np.uint8)
    rgb[..., 1] = 120
    rgb[disc] = (200, 20, 20)
    return rgb, depth


def test_extraction_keeps_colour_depth_and_camera_and_resumes(tmp_path):
    rng = np.random.default_rng(0)
    frames = []
    for k in range(4):
        rgb, depth = _disc_frame(depth_mm=900 + 10 * k)
        frames.append((rng.integers(0, 256, rgb.shape, dtype=np.uint8), depth))
    record(tmp_path / "a.db3", frames, CAM)
    rec = extract_recording(tmp_path / "a.db3", tmp_path / "seq")
    assert set(rec.names) - {"frame_000000"} == {f"frame_{k:06d}" for k in range(1, 5)}
    n = len(rec.names)
    assert (rec.written, rec.reused) == (n, 0)
    assert rec.depth_scale == 1000.0 and rec.intrinsics == CAM
    seq = read_rgbd_sequence(tmp_path / "seq")
    for ref in seq:
        k = max(int(ref.name.split("_")[1]) - 1, 0)
        fr = ref.load()
        assert fr.intrinsics == CAM
        np.testing.assert_array_equal(fr.color, frames[k][0])  # colour is stored losslessly
        ok = fr.depth_m > 0
        # The SDK's alignment leaves a few holes; where it gives depth, it is the recorded one.
        assert ok.mean() > 0.9
        np.testing.assert_allclose(fr.depth_m[ok] * 1000, frames[k][1][ok], atol=1e-6)
    again = extract_recording(tmp_path / "a.db3", tmp_path / "seq")
    assert (again.written, again.reused) == (0, n)
    seen = []
    half = extract_recording(
        tmp_path / "a.db3",
        tmp_path / "half",
        every=2,
        max_frames=2,
        progress=lambda done, total, name: seen.append((done, total, name)),
    )
    assert half.names == rec.names[0:3:2]
    assert seen == [(1, 2, half.names[0]), (2, 2, half.names[1])]
    other_units = tmp_path / "u.db3"
    record(other_units, frames[:1], CAM, units=0.00025)  # an L515's quarter millimetres
    rec = extract_recording(other_units, tmp_path / "u")
    assert rec.depth_scale == 4000.0
    fr = read_rgbd_sequence(tmp_path / "u").load(-1)
    ok = fr.depth_m > 0
    np.testing.assert_allclose(fr.depth_m[ok] * 4000, frames[0][1][ok], atol=1e-6)


def test_depth_is_aligned_to_colour_by_the_recorded_extrinsics(tmp_path):
    rgb, depth = _disc_frame()
    for t in (0.0, 0.02):
        record(tmp_path / f"t{t}.db3", [(rgb, depth)], CAM, translation=(t, 0.0, 0.0))
        extract_recording(tmp_path / f"t{t}.db3", tmp_path / f"t{t}")
        d = read_rgbd_sequence(tmp_path / f"t{t}").load(-1).depth_m
        _vv, uu = np.nonzero(np.abs(d - 1.0) < 0.005)
        # A point of the depth camera is seen fx * t / z pixels to the side by the colour one.
        assert abs(uu.mean() - (80 + CAM.fx * t / 1.0)) < 0.5, (t, uu.mean())


def test_bad_recordings_are_clear_errors(tmp_path, capsys):
    with pytest.raises(InputError, match="does not exist"):
        extract_recording(tmp_path / "none.db3", tmp_path / "o")
    (tmp_path / "x.mkv").write_bytes(b"\0" * 10)
    with pytest.raises(InputError, match=r"\.bag or \.db3"):
        extract_recording(tmp_path / "x.mkv", tmp_path / "o")
    bad = tmp_path / "bad.db3"
    bad.write_bytes(np.random.default_rng(1).integers(0, 256, 4096, dtype=np.uint8).tobytes())
    with pytest.raises(InputError, match="cannot play RealSense recording"):
        extract_recording(bad, tmp_path / "o")
    with pytest.raises(InputError, match="at least 1"):
        extract_recording(bad, tmp_path / "o", every=0)
    assert main(["rgbd", str(bad), "--out", str(tmp_path / "run"), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "cannot play RealSense recording" in err and "Traceback" not in err
    rgb, depth = _disc_frame()
    record(tmp_path / "ok.db3", [(rgb, depth)], CAM)
    argv = ["rgbd", str(tmp_path / "ok.db3"), "--out", str(tmp_path / "r"), "--quiet"]
    assert main([*argv, "--intrinsics", "realsense_d435"]) == 2
    assert "holds its own intrinsics" in capsys.readouterr().err
    assert main(["rgbd", str(tmp_path / "r"), "--out", str(tmp_path / "r2"), "--every", "2"]) == 2
    assert "for recordings" in capsys.readouterr().err


def test_rgbd_on_a_recording_measures_the_fruits(tmp_path, capsys):
    """A synthetic tree recorded as a D400 would (depth at half the colour resolution, 1 mm
    units), then ``pomona rgbd REC.db3`` and ``pomona evaluate`` against the scene's truth."""
    seq = tmp_path / "seq"
    synth = ["--frames", "2", "--sensor", "kinect_v2", "--seed", "3", "--fruits", "8",
             "--leaves", "120", "--cultivars", "red", "--lighting", "cloudy",
             "--resolution", "640x360"]  # fmt: skip
    assert main(["synth", "rgbd", *synth, "--out", str(seq)]) == 0
    frames_in = read_rgbd_sequence(seq)
    cam = frames_in.load(0).intrinsics
    # The depth camera: half the resolution, its pixel (u, v) centred on colour pixel (2u, 2v).
    depth_cam = CameraIntrinsics(
        width=cam.width // 2,
        height=cam.height // 2,
        fx=cam.fx / 2,
        fy=cam.fy / 2,
        cx=cam.cx / 2,
        cy=cam.cy / 2,
    )
    frames = []
    for ref in frames_in:
        fr = ref.load()
        frames.append((fr.color, np.round(fr.depth_m[::2, ::2] * 1000).astype(np.uint16)))
    record(tmp_path / "tree.db3", frames, cam, depth_cam=depth_cam)
    out = tmp_path / "run"
    assert main(["rgbd", str(tmp_path / "tree.db3"), "--out", str(out), "--quiet"]) == 0
    err = capsys.readouterr().err
    assert "frame_000001" in {p.stem for p in (out / "recording" / "color").iterdir()}
    assert "frame_000002" in {p.stem for p in (out / "recording" / "color").iterdir()}
    assert "extracted" in err
    # The truth under the recording's frame names (frame k of the tree is recorded as k + 1).
    truth = json.loads((seq / "truth.json").read_text())
    (tmp_path / "recorded" / "instances").mkdir(parents=True)
    for k, (f, src) in enumerate(zip(truth["frames"], frames_in, strict=True), start=1):
        f["name"] = f"frame_{k:06d}"
        f["instances"] = f"instances/{f['name']}.png"
        shutil.copyfile(
            seq / "instances" / f"{src.name}.png", tmp_path / "recorded" / f["instances"]
        )
    (tmp_path / "recorded" / "truth.json").write_text(json.dumps(truth))
    assert main(["evaluate", str(out), "--truth", str(tmp_path / "recorded" / "truth.json")]) == 0
    ev = json.loads((out / "evaluation.json").read_text())["overall"]
    # Measured: P 1.00, R 0.875, radius RMSE 2.4 mm, centre MAE 2.9 mm (the folder of the
    # full-resolution frames: 1.00, 0.94, 2.8, 3.3).
    assert ev["precision"] >= 0.9 and ev["recall"] >= 0.75, ev
    assert ev["radius_rmse_mm"] < 3.5 and ev["center_mae_mm"] < 4.5, ev
    # A rerun reuses the extracted frames and the results.
    assert main(["rgbd", str(tmp_path / "tree.db3"), "--out", str(out), "--quiet"]) == 0
    assert "0 extracted" in capsys.readouterr().err
