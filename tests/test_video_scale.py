"""pomona.video.scale: ArUco detection, metric scale and the markers' world frame on synthetic
views with known poses and marker corners."""

import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from exact_sfm import exact_reconstruction
from pomona.camera import CameraIntrinsics
from pomona.errors import InputError
from pomona.io.rgbd import read_color
from pomona.synth.views import ViewsSpec, write_views_dataset
from pomona.video.scale import (
    MarkerDetection,
    MarkerDetectionConfig,
    ScaleConfig,
    apply_scale,
    cameras_json,
    detect_markers,
    marker_scale,
    triangulate_point,
)
from pomona.video.sfm import Reconstruction

SPEC = ViewsSpec(
    frames=10, seed=0, resolution=(640, 360), arc_deg=40, n_fruits=20, n_leaves=400, n_markers=3
)
SIDE = SPEC.marker_size_m


@pytest.fixture(scope="module")
def views(tmp_path_factory):
    root = tmp_path_factory.mktemp("scale_views")
    truth = write_views_dataset(root, SPEC)
    names = [Path(f["image"]).name for f in truth["frames"]]
    world_from_cam = {
        n: np.array(f["world_from_cam"]) for n, f in zip(names, truth["frames"], strict=True)
    }
    corners = {m["id"]: np.array(m["corners_world"]) for m in truth["markers"]}
    intr = CameraIntrinsics.from_open3d_dict(truth["intrinsics"])
    images = {n: read_color(root / "images" / n) for n in names}
    detections = {n: detect_markers(images[n]) for n in names}
    return {
        "root": root,
        "names": names,
        "world_from_cam": world_from_cam,
        "corners": corners,
        "intr": intr,
        "images": images,
        "detections": detections,
    }


def _project(views, name, X):
    cam_from_world = np.linalg.inv(views["world_from_cam"][name])
    return views["intr"].project(X @ cam_from_world[:3, :3].T + cam_from_world[:3, 3])


def _rotation(rng) -> np.ndarray:
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def _model_rec(views, s0: float, R0: np.ndarray, t0: np.ndarray) -> Reconstruction:
    """The true poses in a model frame ``x_model = s0 R0 x_world + t0`` (an SfM without errors)."""
    poses = {}
    for n, wfc in views["world_from_cam"].items():
        cfw = np.linalg.inv(wfc)
        R = cfw[:3, :3] @ R0.T
        poses[n] = np.concatenate([R, (s0 * cfw[:3, 3] - R @ t0)[:, None]], axis=1)
    return exact_reconstruction({n: poses[n] for n in views["names"]}, views["intr"])


def _marker_frame(corners: np.ndarray):
    """(R rows = the marker's x, y, z in world coordinates, centre) of true corners."""
    x = corners[1] - corners[0]
    x /= np.linalg.norm(x)
    y = corners[3] - corners[0]
    y -= (y @ x) * x
    y /= np.linalg.norm(y)
    return np.stack([x, y, np.cross(x, y)]), corners.mean(axis=0)


# --- detection ---------------------------------------------------------------------------------
def test_detection_in_a_frontal_frame(views):
    name = views["names"][5]
    dets = views["detections"][name]
    assert [d.id for d in dets] == sorted(views["corners"])  # every marker, sorted by id
    for d in dets:
        err = np.linalg.norm(d.corners - _project(views, name, views["corners"][d.id]), axis=1)
        assert err.max() < 1.0, (d.id, err)  # measured 0.4 px at most
        assert d.corners.shape == (4, 2) and d.edge_rms_px < 0.5
    grey = detect_markers(views["images"][name][..., 1])
    assert [d.id for d in grey] == [d.id for d in dets]


def _corner_errors(views, settings: MarkerDetectionConfig):
    errs, radial = [], []
    for n in views["names"]:
        for d in detect_markers(views["images"][n], settings=settings):
            uv = _project(views, n, views["corners"][d.id])
            out = (uv - uv.mean(axis=0)) / np.linalg.norm(uv - uv.mean(axis=0), axis=1)[:, None]
            errs.append(d.corners - uv)
            radial.append(np.sum((d.corners - uv) * out, axis=1))
    return np.concatenate(errs), np.concatenate(radial)


def test_edge_lines_on_linear_intensity_are_unbiased(views):
    """Lines fitted to the edges on linear intensities: RMS 0.29 px, no bias (on gamma-encoded
    intensities the square shrinks by 0.37 px; OpenCV's sub-pixel corners by 0.55 px)."""
    err, radial = _corner_errors(views, MarkerDetectionConfig())
    assert len(err) >= 4 * 25
    assert np.sqrt(np.mean(err**2)) < 0.4 and abs(radial.mean()) < 0.12
    _, radial_gamma = _corner_errors(views, MarkerDetectionConfig(linearize_srgb=False))
    assert radial_gamma.mean() < -0.2


def test_detection_errors():
    with pytest.raises(InputError, match="unknown ArUco dictionary"):
        detect_markers(np.zeros((20, 20, 3), np.uint8), "DICT_9X9_1")
    with pytest.raises(InputError, match="uint8"):
        detect_markers(np.zeros((20, 20, 3), np.float32))
    assert detect_markers(np.zeros((40, 40, 3), np.uint8)) == ()
    with pytest.raises(InputError):
        MarkerDetectionConfig(refine="apriltag")


# --- scale and world frame ---------------------------------------------------------------------
def test_triangulate_point_exact():
    rng = np.random.default_rng(1)
    X = np.array([0.2, -0.1, 3.0])
    Ps = []
    for _ in range(4):
        R = cv2.Rodrigues(rng.normal(0, 0.1, 3))[0]
        t = rng.normal(0, 0.3, 3)
        Ps.append(np.concatenate([R, t[:, None]], axis=1))
    Ps = np.array(Ps)
    xc = Ps[:, :, :3] @ X + Ps[:, :, 3]
    xn = xc[:, :2] / xc[:, 2:]
    np.testing.assert_allclose(triangulate_point(Ps, xn), X, atol=1e-9)
    noisy = xn + rng.normal(0, 1e-3, xn.shape)
    assert np.linalg.norm(triangulate_point(Ps, noisy) - X) < 0.05


@pytest.mark.parametrize("seed", [0, 1])
def test_scale_and_world_frame_from_exact_poses(views, seed):
    rng = np.random.default_rng(seed)
    s0 = float(rng.uniform(0.2, 5.0))
    rec = _model_rec(views, s0, _rotation(rng), rng.normal(0, 2, 3))
    res = marker_scale(rec, views["detections"], ScaleConfig(marker_side_m=SIDE))
    assert res.source == "markers" and res.warning is None
    assert res.markers_used == (0, 1, 2) and res.n_lengths == 18 and res.frame_marker == 0
    # Measured: 0.23 % too small (the corners' detection), stated 0.01-0.02 %.
    assert res.metres_per_unit == pytest.approx(1 / s0, rel=0.004)
    assert 0 < res.relative_std < 0.004
    # Every marker's corners in the world frame: the truth in marker 0's frame (measured 1.7 mm
    # at most).
    R_m, c_m = _marker_frame(views["corners"][0])
    T = res.world_from_model
    for i, cm in res.corners_model.items():
        got = cm @ T[:3, :3].T + T[:3, 3]
        want = (views["corners"][i] - c_m) @ R_m.T
        assert np.linalg.norm(got - want, axis=1).max() < 3e-3, i
    # Marker 0's corners sit at (-+s/2, -+s/2, 0): x along its top edge, y down its left edge.
    got0 = res.corners_model[0] @ T[:3, :3].T + T[:3, 3]
    h = SIDE / 2
    np.testing.assert_allclose(got0, [[-h, -h, 0], [h, -h, 0], [h, h, 0], [-h, h, 0]], atol=2e-3)
    # z points into the board: the cameras are at negative z.
    world = apply_scale(rec, res)
    assert np.all(world.centers()[:, 2] < -0.5)
    np.testing.assert_allclose(np.linalg.det(T[:3, :3]), res.metres_per_unit**3, rtol=1e-9)


def test_apply_scale_and_cameras_json(views):
    rng = np.random.default_rng(3)
    rec = _model_rec(views, 2.5, _rotation(rng), rng.normal(0, 1, 3))
    res = marker_scale(rec, views["detections"], ScaleConfig(marker_side_m=SIDE))
    world = apply_scale(rec, res)
    R_m, c_m = _marker_frame(views["corners"][0])
    doc = json.loads(json.dumps(cameras_json(rec, res), allow_nan=False))
    assert doc["units"] == "m" and doc["intrinsics"]["camera_model"] == "PINHOLE"
    assert [f["image"] for f in doc["frames"]] == views["names"]
    for f in doc["frames"]:
        R, t = np.array(f["R"]), np.array(f["t"])
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-9)
        # The camera centre in metres in the markers' frame: 10 mm off at most, at 1 m from
        # marker 0 whose triangulated corners (0.3-1.7 mm off) orient the frame to 0.6 deg.
        want = (views["world_from_cam"][f["image"]][:3, 3] - c_m) @ R_m.T
        assert np.linalg.norm(-R.T @ t - want) < 0.02
        np.testing.assert_allclose(world.cam_from_world[f["image"]], np.c_[R, t], atol=1e-12)
        # x_cam = R x_world + t projects the world corners onto the detections.
        for d in views["detections"][f["image"]]:
            Xw = (views["corners"][d.id] - c_m) @ R_m.T
            uv = views["intr"].project(Xw @ R.T + t)
            assert np.linalg.norm(uv - d.corners, axis=1).max() < 2.0
    json.dumps(res.to_json(), allow_nan=False)


def test_outlier_marker_rejected(views):
    rec = _model_rec(views, 1.0, np.eye(3), np.zeros(3))
    dets = {
        n: tuple(
            MarkerDetection(d.id, d.corners.mean(0) + 1.05 * (d.corners - d.corners.mean(0)))
            if d.id == 1
            else d
            for d in ds
        )
        for n, ds in views["detections"].items()
    }
    res = marker_scale(rec, dets, ScaleConfig(marker_side_m=SIDE))
    assert res.markers_used == (0, 2) and res.markers_rejected == (1,)
    assert res.marker_scales[1] < 0.97 and res.metres_per_unit == pytest.approx(1.0, rel=0.004)


def test_no_scale_is_said_never_guessed(views):
    rec = _model_rec(views, 1.0, np.eye(3), np.zeros(3))
    for res in (
        marker_scale(rec, views["detections"], ScaleConfig()),  # no marker size
        marker_scale(rec, {}, ScaleConfig(marker_side_m=SIDE)),  # no markers
        # each marker in one view only
        marker_scale(
            rec,
            {views["names"][0]: views["detections"][views["names"][0]]},
            ScaleConfig(marker_side_m=SIDE),
        ),
    ):
        assert res.source == "none" and res.metres_per_unit is None
        assert res.world_from_model is None and "model units" in res.warning
        doc = res.to_json()
        assert doc["units"] == "model" and doc["metres_per_unit"] is None
        assert apply_scale(rec, res) is rec
        assert cameras_json(rec, res)["units"] == "model"
    # One marker only: a scale, with a warning that its uncertainty is its own sides'.
    one = {n: tuple(d for d in ds if d.id == 2) for n, ds in views["detections"].items()}
    res = marker_scale(rec, one, ScaleConfig(marker_side_m=SIDE))
    assert res.markers_used == (2,) and "one marker" in res.warning
    assert 0 < res.relative_std < 0.01


def test_scale_config_errors():
    with pytest.raises(InputError, match="5-2000 mm"):
        ScaleConfig(marker_side_m=100.0)  # millimetres given as metres
    with pytest.raises(InputError, match="2 views"):
        ScaleConfig(marker_side_m=0.1, min_views=1)


# --- the real SfM ------------------------------------------------------------------------------
@pytest.mark.slow
def test_marker_scale_on_the_sfm_model(views, tmp_path):
    pytest.importorskip("pycolmap")
    from pomona.video.sfm import reconstruct

    names = views["names"]
    rec = reconstruct(views["root"] / "images", names, tmp_path, intrinsics=views["intr"])
    res = marker_scale(rec, views["detections"], ScaleConfig(marker_side_m=SIDE))
    assert res.source == "markers" and res.markers_used == (0, 1, 2)
    world = apply_scale(rec, res)
    c = world.centers()
    ct = np.array([views["world_from_cam"][n][:3, 3] for n in world.names])
    i, j = np.triu_indices(len(c), 1)
    d, dt = np.linalg.norm(c[i] - c[j], axis=1), np.linalg.norm(ct[i] - ct[j], axis=1)
    scale_error = np.sum(d * dt) / np.sum(dt * dt) - 1
    # Measured -0.5 to -0.75 % (stated 0.21-0.24 %) at 640x360 over 10 frames on a 40 deg arc
    # (30 frames at 1280x720 on 100 deg: 0.01 %).
    assert abs(scale_error) < 0.015
    assert abs(scale_error) < 5 * res.relative_std + 0.002
    # In the canopy, where fruit are measured: distances between the markers' centres (measured
    # -0.26 %).
    ids = sorted(res.corners_model)
    mc = np.array([res.corners_model[k].mean(axis=0) for k in ids]) * res.metres_per_unit
    mt = np.array([views["corners"][k].mean(axis=0) for k in ids])
    i, j = np.triu_indices(len(ids), 1)
    d, dt = np.linalg.norm(mc[i] - mc[j], axis=1), np.linalg.norm(mt[i] - mt[j], axis=1)
    assert abs(np.sum(d * dt) / np.sum(dt * dt) - 1) < 0.007
    # Marker corners in the world frame within a few mm of the truth in marker 0's frame.
    R_m, c_m = _marker_frame(views["corners"][0])
    T = res.world_from_model
    for k, cm in res.corners_model.items():
        got = cm @ T[:3, :3].T + T[:3, 3]
        want = (views["corners"][k] - c_m) @ R_m.T
        assert np.linalg.norm(got - want, axis=1).max() < 6e-3
    assert math.isfinite(res.std)


# --- the focal length from the markers --------------------------------------------------------
def test_focal_length_from_markers(views):
    """Ten views of three markers over a 40-degree arc: the bundle's focal within 4 % of the
    truth (measured -1.7 %, stated std 2.5 %; each detection on its own, step 1: +20 %)."""
    from pomona.video.calibrate import calibrate_from_markers

    cal = calibrate_from_markers(views["detections"], (640, 360))
    f_true = views["intr"].fx
    assert abs(cal.focal_px / f_true - 1) < 0.04, cal.to_json()
    assert abs(cal.focal_px - f_true) < 3 * cal.focal_std_px
    assert abs(cal.first_focal_px / f_true - 1) > 0.05  # the bundle is what gets it right
    assert cal.n_keyframes == len(views["names"]) and cal.n_markers == 3 and cal.rms_px < 0.5
    assert cal.intrinsics.cx == pytest.approx(319.5) and cal.intrinsics.fy == cal.focal_px


def test_focal_from_too_few_markers_is_refused(views):
    from pomona.errors import FitError
    from pomona.video.calibrate import calibrate_from_markers

    few = dict(list(views["detections"].items())[:2])
    with pytest.raises(FitError, match="keyframe"):
        calibrate_from_markers(few, (640, 360))


def test_bad_calibration_settings_are_refused():
    from pomona.errors import InputError
    from pomona.video.calibrate import MarkerCalibrationConfig

    with pytest.raises(InputError, match="focal_guess"):
        MarkerCalibrationConfig(focal_guess=20.0)
