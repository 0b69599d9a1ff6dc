"""Raw frames of a calibrated rig registered: ``pomona.io.rig`` and ``pomona rgbd RAW --rig``.

The rig is the synthetic Azure Kinect's (``pomona.synth.k4a``: Brown-Conrady lenses, 32 mm
apart) written out as a rig calibration; its raw frames are saved as images, as a Kinect v2 or a
home-made rig's software would. The truth is the colour camera's own render of the scene.
"""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

import pomona.synth.k4a as A
from pomona.cli.main import main
from pomona.errors import InputError
from pomona.io.azure import parse_calibration
from pomona.io.rgbd import read_rgbd_sequence
from pomona.io.rig import read_rig, register_folder
from pomona.registration import depth_to_color
from pomona.synth.scene import SceneConfig, make_scene, rgbd_camera_poses
from registration_checks import check_registered

D_CAM, C_CAM = parse_calibration(json.dumps(A.calibration_json()), A.DEPTH_SIZE, A.COLOR_SIZE)


def _camera_json(cam) -> dict:
    k = cam.matrix
    return {"width": cam.width, "height": cam.height, "fx": k[0, 0], "fy": k[1, 1],
            "cx": k[0, 2], "cy": k[1, 2], "distortion": list(cam.distortion)}  # fmt: skip


def rig_json() -> dict:
    rot, trans = depth_to_color(D_CAM, C_CAM)
    return {
        "color": _camera_json(C_CAM),
        "depth": _camera_json(D_CAM),
        "depth_to_color": {"rotation": list(rot.ravel()), "translation_m": list(trans)},
        "depth_scale": 1000,
    }


@pytest.fixture(scope="module")
def raw(tmp_path_factory):
    scene = make_scene(SceneConfig(n_fruits=14, n_leaves=150), seed=5)
    pose = rgbd_camera_poses(scene, 1, (1.1,), rng=2)[0]
    frame = A.capture(scene, pose, A.calibration_json())
    root = tmp_path_factory.mktemp("rig")
    (root / "raw" / "color").mkdir(parents=True)
    (root / "raw" / "depth").mkdir()
    for name in ("a", "b"):
        cv2.imwrite(str(root / "raw" / "color" / f"{name}.png"), frame.color_raw[:, :, ::-1])
        cv2.imwrite(str(root / "raw" / "depth" / f"{name}.png"), frame.depth_raw)
    (root / "rig.json").write_text(json.dumps(rig_json()))
    return root, frame


def test_rig_frames_are_registered(raw, tmp_path):
    root, frame = raw
    rig = read_rig(root / "rig.json")
    rec = register_folder(root / "raw", rig, tmp_path / "seq")
    assert rec.names == ("a", "b") and (rec.written, rec.reused) == (2, 0)
    ref = next(iter(read_rgbd_sequence(tmp_path / "seq"))).load()
    assert ref.intrinsics == C_CAM.pinhole()
    check_registered(ref, frame, rig.depth, rig.color)
    assert register_folder(root / "raw", rig, tmp_path / "seq").reused == 2


def test_pomona_rgbd_with_a_rig(raw, tmp_path):
    root, frame = raw
    out = tmp_path / "run"
    argv = ["rgbd", str(root / "raw"), "--rig", str(root / "rig.json"), "--out", str(out)]
    assert main([*argv, "--quiet"]) == 0
    fruits = json.loads((out / "fruits.json").read_text())["fruits"]
    assert {f["frame"] for f in fruits} == {"a", "b"}
    truth = [f for f in frame.truth.fruits if f.visible_fraction > 0.6]
    errs = []
    for f in truth:
        near = [e for e in fruits if e["frame"] == "a"
                and np.linalg.norm(np.array(e["center_m"]) - f.center_cam) < 0.015]  # fmt: skip
        if near:
            errs.append(near[0]["diameter_mm"] - f.diameter_m * 1000)
    assert len(errs) >= 4 and np.median(np.abs(errs)) < 3.0


def test_bad_rigs_are_clear_errors(raw, tmp_path, capsys):
    root, _ = raw
    good = rig_json()

    def write(d):
        p = tmp_path / "bad.json"
        p.write_text(json.dumps(d))
        return p

    with pytest.raises(InputError, match="cannot read rig"):
        read_rig(tmp_path / "none.json")
    with pytest.raises(InputError, match="needs color, depth"):
        read_rig(write({"color": good["color"]}))
    bad = json.loads(json.dumps(good))
    bad["depth"]["distortion"] = [0.1, 0.2, 0.3]
    with pytest.raises(InputError, match="3 coefficients"):
        read_rig(write(bad))
    bad = json.loads(json.dumps(good))
    bad["depth_to_color"]["rotation"] = [1, 0, 0, 0, 2, 0, 0, 0, 1]
    with pytest.raises(InputError, match="not a rotation"):
        read_rig(write(bad))
    bad = json.loads(json.dumps(good))
    bad["depth_to_color"]["translation_m"] = [32.0, 0, 0]
    with pytest.raises(InputError, match="in metres"):
        read_rig(write(bad))
    bad = json.loads(json.dumps(good))
    bad["color"]["width"] = 1300
    with pytest.raises(InputError, match="its camera"):
        register_folder(root / "raw", read_rig(write(bad)), tmp_path / "seq")
    with pytest.raises(InputError, match="no color/ folder"):
        register_folder(tmp_path, read_rig(root / "rig.json"), tmp_path / "seq")
    argv = [
        "rgbd",
        str(root / "raw"),
        "--rig",
        str(root / "rig.json"),
        "--out",
        str(tmp_path / "o"),
    ]
    assert main([*argv, "--intrinsics", "kinect_v2"]) == 2
    assert "--rig registers" in capsys.readouterr().err


def test_depth_at_the_edge_of_the_depth_cameras_view_is_not_trusted():
    """Colour pixels the depth camera would not see half a metre out get no depth, though the
    background behind them is in its view: a fruit there would be placed on the background."""
    from pomona.registration import LensCamera, Registration, seen_up_close

    k = np.array([[300.0, 0, 159.5], [0, 300.0, 119.5], [0, 0, 1]])
    color = LensCamera(k, np.zeros(8), 320, 240)
    # the depth camera 5 cm to the colour camera's right (x_c = x_d - 0.05)
    depth = LensCamera(k, np.zeros(8), 320, 240, translation=np.array([0.05, 0.0, 0.0]))
    reg = Registration(depth, color)
    _, d = reg(np.zeros((240, 320, 3), np.uint8), np.full((240, 320), 3.0))
    up_close = seen_up_close(depth, color.pinhole(), *depth_to_color(depth, color), 0.5)
    # a band along one edge, as wide as the parallax between 0.5 m and the edge of the image
    band = 300 * 0.05 / 0.5
    cols = np.flatnonzero(~up_close.all(axis=0))
    assert abs(len(cols) - band) <= 2
    assert np.all(d[:, cols] == 0)
    inner = np.setdiff1d(np.arange(10, 310), cols)
    assert np.allclose(d[5:-5, inner], 3.0, atol=1e-6)


# An iai_kinect2 calibration as its kinect2_calibration writes it (OpenCV YAML; numbers of a
# real unit's order of magnitude).
IAI_COLOR = np.array([[1058.9, 0.0, 955.3], [0.0, 1060.2, 538.1], [0.0, 0.0, 1.0]])
IAI_COLOR_DIST = np.array([[0.049, -0.061, -0.0012, 0.0009, 0.018]])
IAI_IR = np.array([[365.8, 0.0, 257.2], [0.0, 366.1, 205.9], [0.0, 0.0, 1.0]])
IAI_IR_DIST = np.array([[0.091, -0.268, 0.0003, -0.0004, 0.094]])
IAI_ROT = cv2.Rodrigues(np.array([0.002, -0.004, 0.001]))[0]
IAI_TRANS = np.array([[-0.0521], [0.0004], [0.0012]])


def write_iai(folder, trans=IAI_TRANS, shift=-14.0, skip=()):
    folder.mkdir(parents=True, exist_ok=True)
    files = {
        "calib_color.yaml": {"cameraMatrix": IAI_COLOR, "distortionCoefficients": IAI_COLOR_DIST},
        "calib_ir.yaml": {"cameraMatrix": IAI_IR, "distortionCoefficients": IAI_IR_DIST},
        "calib_pose.yaml": {"rotation": IAI_ROT, "translation": trans},
        "calib_depth.yaml": {"depthShift": shift},
    }
    for name, nodes in files.items():
        if name in skip:
            continue
        fs = cv2.FileStorage(str(folder / name), cv2.FILE_STORAGE_WRITE)
        for key, value in nodes.items():
            fs.write(key, value)
        fs.release()
    return folder


def test_an_iai_kinect2_calibration_is_a_rig(tmp_path):
    from pomona.io.rig import read_iai_kinect2

    rig = read_rig(write_iai(tmp_path / "calib"))
    direct = read_iai_kinect2(tmp_path / "calib")
    np.testing.assert_array_equal(rig.depth.translation, direct.depth.translation)
    assert (rig.color.width, rig.color.height, rig.depth.width, rig.depth.height) == (
        1920, 1080, 512, 424,
    )  # fmt: skip
    np.testing.assert_allclose(rig.color.matrix, IAI_COLOR)
    np.testing.assert_allclose(rig.depth.matrix, IAI_IR)
    np.testing.assert_allclose(rig.color.distortion[:5], IAI_COLOR_DIST.ravel())
    np.testing.assert_allclose(rig.depth.distortion[:5], IAI_IR_DIST.ravel())
    # The same rig written as pomona's JSON reads the same.
    same = {
        "color": {"width": 1920, "height": 1080, "fx": 1058.9, "fy": 1060.2, "cx": 955.3,
                  "cy": 538.1, "distortion": IAI_COLOR_DIST.ravel().tolist()},
        "depth": {"width": 512, "height": 424, "fx": 365.8, "fy": 366.1, "cx": 257.2,
                  "cy": 205.9, "distortion": IAI_IR_DIST.ravel().tolist()},
        "depth_to_color": {"rotation": IAI_ROT.ravel().tolist(),
                           "translation_m": IAI_TRANS.ravel().tolist()},
        "depth_offset_m": -0.014,
    }  # fmt: skip
    (tmp_path / "rig.json").write_text(json.dumps(same))
    ref = read_rig(tmp_path / "rig.json")
    np.testing.assert_allclose(rig.depth.rotation, ref.depth.rotation, atol=1e-12)
    np.testing.assert_allclose(rig.depth.translation, ref.depth.translation, atol=1e-12)
    assert rig.depth_offset_m == pytest.approx(-0.014) == ref.depth_offset_m
    # x_color = R x_ir + t: the IR camera's centre lies at t in the colour frame.
    centre = rig.depth.rotation.T @ -rig.depth.translation
    np.testing.assert_allclose(centre, IAI_TRANS.ravel(), atol=1e-12)
    assert (
        read_iai_kinect2(write_iai(tmp_path / "noshift", skip=("calib_depth.yaml",))).depth_offset_m
        == 0
    )


def test_the_depth_shift_is_applied_and_bad_iai_calibrations_are_clear_errors(tmp_path):
    rig = read_rig(write_iai(tmp_path / "calib", shift=-14.0))
    raw = tmp_path / "raw"
    (raw / "color").mkdir(parents=True)
    (raw / "depth").mkdir()
    cv2.imwrite(str(raw / "color" / "f.png"), np.full((1080, 1920, 3), 90, np.uint8))
    cv2.imwrite(str(raw / "depth" / "f.png"), np.full((424, 512), 1200, np.uint16))
    register_folder(raw, rig, tmp_path / "seq")
    ref = next(iter(read_rgbd_sequence(tmp_path / "seq"))).load()
    seen = ref.depth_m[ref.depth_m > 0]
    assert seen.size > 0.5 * ref.depth_m.size
    # A wall 1.2 m from the IR camera, 14 mm less after its depth shift, is 1.2 mm farther
    # from the colour camera (t_z): x_color = R x_ir + t.
    assert np.median(seen) == pytest.approx(1.2 - 0.014 + 0.0012, abs=0.001)

    with pytest.raises(InputError, match=r"calib_pose\.yaml is missing"):
        read_rig(write_iai(tmp_path / "a", skip=("calib_pose.yaml",)))
    with pytest.raises(InputError, match="in metres"):
        read_rig(write_iai(tmp_path / "b", trans=IAI_TRANS * 1000))
    with pytest.raises(InputError, match="depth offset"):
        read_rig(write_iai(tmp_path / "c", shift=-140000.0))
    bad = write_iai(tmp_path / "d")
    (bad / "calib_ir.yaml").write_text("%YAML:1.0\ncameraMatrix: [unclosed\n")
    with pytest.raises(InputError, match=r"calib_ir\.yaml"):
        read_rig(bad)
    bad = write_iai(tmp_path / "e")
    (bad / "calib_color.yaml").write_text("%YAML:1.0\nsomething: 1\n")
    with pytest.raises(InputError, match="has no cameraMatrix"):
        read_rig(bad)
