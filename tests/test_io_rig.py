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
