"""pomona.video.sfm: pycolmap orientation checked against the synthetic views' true poses."""

import json
from pathlib import Path

import cv2  # before pycolmap
import numpy as np
import pytest

from pomona.camera import CameraIntrinsics
from pomona.errors import FitError, InputError
from pomona.synth.views import ViewsSpec, write_views_dataset
from pomona.video.sfm import Reconstruction, SfmConfig, load_reconstruction, reconstruct

pycolmap = pytest.importorskip("pycolmap")

SPEC = ViewsSpec(
    frames=10, seed=0, resolution=(640, 360), arc_deg=40, n_fruits=20, n_leaves=400, n_markers=3
)


@pytest.fixture(scope="module")
def views(tmp_path_factory):
    root = tmp_path_factory.mktemp("sfm_views")
    truth = write_views_dataset(root, SPEC)
    names = [Path(f["image"]).name for f in truth["frames"]]
    world_from_cam = {
        n: np.array(f["world_from_cam"]) for n, f in zip(names, truth["frames"], strict=True)
    }
    intr = CameraIntrinsics.from_open3d_dict(truth["intrinsics"])
    return root, names, world_from_cam, intr


@pytest.fixture(scope="module")
def rec_known_k(views, tmp_path_factory):
    root, names, _, intr = views
    work = tmp_path_factory.mktemp("sfm_work")
    calls = []
    rec = reconstruct(
        root / "images", names, work, intrinsics=intr, progress=lambda *a: calls.append(a)
    )
    return rec, work, calls


def umeyama(src: np.ndarray, dst: np.ndarray):
    """Similarity (s, R, t) with dst ~ s R src + t (least squares)."""
    ms, md = src.mean(0), dst.mean(0)
    A, B = src - ms, dst - md
    U, S, Vt = np.linalg.svd(B.T @ A / len(src))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    R = U @ D @ Vt
    s = np.trace(np.diag(S) @ D) / np.mean(np.sum(A**2, axis=1))
    return s, R, md - s * R @ ms


def pose_errors(rec: Reconstruction, world_from_cam: dict):
    """Camera-centre errors (m, after a similarity on the centres) and rotation errors (deg,
    after the best common rotation) of every registered image."""
    c = rec.centers()
    ct = np.array([world_from_cam[n][:3, 3] for n in rec.names])
    s, R, t = umeyama(c, ct)
    centre = np.linalg.norm(s * c @ R.T + t - ct, axis=1)
    M = sum(rec.cam_from_world[n][:, :3].T @ world_from_cam[n][:3, :3].T for n in rec.names)
    U, _, Vt = np.linalg.svd(M)
    model_from_world = U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt
    rot = []
    for n in rec.names:
        D = rec.cam_from_world[n][:, :3] @ model_from_world @ world_from_cam[n][:3, :3]
        rot.append(np.degrees(np.arccos(np.clip((np.trace(D) - 1) / 2, -1, 1))))
    return centre, np.array(rot), (s, R, t)


@pytest.mark.slow
def test_known_intrinsics_poses_match_truth(views, rec_known_k):
    _, names, world_from_cam, intr = views
    rec, work, calls = rec_known_k
    assert rec.names == tuple(names) and rec.n_registered == rec.n_input == len(names)
    assert [c[2] for c in calls] == ["features", "matching", "mapping"]
    assert rec.camera_model == "PINHOLE" and not np.any(rec.dist_coeffs)
    assert rec.intrinsics.fx == pytest.approx(intr.fx) and rec.intrinsics.cx == intr.cx
    centre, rot, _ = pose_errors(rec, world_from_cam)
    # Measured: centres 1.0 mm RMS (1.5 max) on a 1.5 m arc, rotations 0.10 deg at most.
    assert np.sqrt(np.mean(centre**2)) < 2.0e-3 and centre.max() < 3.5e-3
    assert rot.max() < 0.3
    assert len(rec.points) > 200 and np.median(rec.point_error) < 1.0
    assert (work / "database.db").is_file() and (work / "model" / "model.json").is_file()


@pytest.mark.slow
def test_observations_and_projection_agree(rec_known_k):
    """The model reprojects its points onto its observations with no offset: COLMAP's pixel
    centres at +0.5 are converted the same way for the camera and the keypoints."""
    rec = rec_known_k[0]
    offsets = []
    for n in rec.names:
        d = rec.project(n, rec.points[rec.point_index[n]]) - rec.observations[n]
        assert np.median(np.linalg.norm(d, axis=1)) < 0.7
        offsets.append(d)
    mean = np.concatenate(offsets).mean(axis=0)
    assert np.all(np.abs(mean) < 0.05), mean
    # Observations reach the left third of the images (see the masks test).
    assert min(o[:, 0].min() for o in rec.observations.values()) < rec.intrinsics.width / 3 - 20


@pytest.mark.slow
def test_save_load_round_trip(rec_known_k, tmp_path):
    rec, work, _ = rec_known_k
    for back in (load_reconstruction(work / "model"), _saved(rec, tmp_path)):
        assert back.names == rec.names and back.input_names == rec.input_names
        assert back.intrinsics == rec.intrinsics and back.camera_model == rec.camera_model
        np.testing.assert_array_equal(back.dist_coeffs, rec.dist_coeffs)
        for a in ("points", "point_error", "colors"):
            np.testing.assert_array_equal(getattr(back, a), getattr(rec, a))
        for n in rec.names:
            np.testing.assert_array_equal(back.cam_from_world[n], rec.cam_from_world[n])
            np.testing.assert_array_equal(back.observations[n], rec.observations[n])
            np.testing.assert_array_equal(back.point_index[n], rec.point_index[n])
        np.testing.assert_array_equal(
            back.project(rec.names[3], rec.points), rec.project(rec.names[3], rec.points)
        )


@pytest.mark.slow
def test_rerun_gives_the_same_model(views, rec_known_k, tmp_path):
    """The same images and settings give the same model bit for bit: the images are numbered
    in name order (not in the order their features finish) and the mapper is seeded."""
    root, names, _, intr = views
    first, work, _ = rec_known_k
    again = reconstruct(root / "images", names, tmp_path, intrinsics=intr)
    for w in (work, tmp_path):
        db = pycolmap.Database.open(str(w / "database.db"))
        try:
            ids = {im.name: im.image_id for im in db.read_all_images()}
        finally:
            db.close()
        assert [ids[n] for n in sorted(names)] == list(range(1, len(names) + 1))
    assert again.names == first.names and again.intrinsics == first.intrinsics
    for n in first.names:
        np.testing.assert_array_equal(again.cam_from_world[n], first.cam_from_world[n])
        np.testing.assert_array_equal(again.observations[n], first.observations[n])
        np.testing.assert_array_equal(again.point_index[n], first.point_index[n])
    np.testing.assert_array_equal(again.points, first.points)


def _saved(rec, d):
    rec.save(d)
    return load_reconstruction(d)


@pytest.mark.slow
def test_self_calibration_finds_the_focal_length(views, tmp_path):
    root, names, world_from_cam, intr = views
    rec = reconstruct(root / "images", names, tmp_path)
    assert rec.n_registered == len(names) and rec.camera_model == "SIMPLE_RADIAL"
    # Measured: fx 495.2 against 492.8 (0.5 %), centres 1.1 mm RMS.
    assert rec.intrinsics.fx == pytest.approx(intr.fx, rel=0.015)
    assert abs(rec.dist_coeffs[0]) < 0.05 and not np.any(rec.dist_coeffs[1:])
    centre, rot, _ = pose_errors(rec, world_from_cam)
    assert np.sqrt(np.mean(centre**2)) < 2.0e-3 and rot.max() < 0.3
    # undistort inverts the model's distortion.
    xn = np.array([[0.3, -0.2], [-0.55, 0.31], [0.0, 0.0]])
    np.testing.assert_allclose(rec.undistort(rec.distort(xn)), xn, atol=1e-10)


@pytest.mark.slow
def test_masks_keep_features_out(views, tmp_path):
    root, names, _, intr = views
    sub = names[:6]
    mask = np.zeros((intr.height, intr.width), bool)
    mask[:, : intr.width // 3] = True  # no features in the left third
    rec = reconstruct(
        root / "images", sub, tmp_path, intrinsics=intr, masks={n: mask for n in sub[1:]}
    )
    assert rec.n_registered == len(sub)
    for n in sub[1:]:
        assert rec.observations[n][:, 0].min() > intr.width / 3 - 2


@pytest.mark.slow
def test_noise_images_fail_clearly(tmp_path):
    rng = np.random.default_rng(0)
    names = [f"noise_{i}.png" for i in range(6)]
    for n in names:
        cv2.imwrite(str(tmp_path / n), rng.integers(0, 256, (240, 320, 3), dtype=np.uint8))
    with pytest.raises(FitError, match=r"0 of 6 images registered.*few matches"):
        reconstruct(tmp_path, names, tmp_path / "work")


def test_clear_input_errors(tmp_path):
    names = [f"im_{i}.png" for i in range(4)]
    for n in names:
        cv2.imwrite(str(tmp_path / n), np.full((48, 64, 3), 128, np.uint8))
    intr = CameraIntrinsics(64, 48, 60.0, 60.0, 31.5, 23.5)
    work = tmp_path / "work"
    with pytest.raises(InputError, match="at least 3 images, got 2"):
        reconstruct(tmp_path, names[:2], work)
    with pytest.raises(InputError, match="not found"):
        reconstruct(tmp_path, [*names[:3], "missing.png"], work)
    with pytest.raises(InputError, match="unique"):
        reconstruct(tmp_path, [names[0], *names[:3]], work)
    with pytest.raises(InputError, match="intrinsics are for 128x96"):
        reconstruct(tmp_path, names, work, intrinsics=intr.scaled(128, 96))
    with pytest.raises(InputError, match="mask of"):
        reconstruct(tmp_path, names, work, masks={names[0]: np.zeros((10, 10), bool)})
    with pytest.raises(InputError, match="not among the images"):
        reconstruct(tmp_path, names, work, masks={"other.png": np.zeros((48, 64), bool)})
    for bad in (
        {"matcher": "vocab"},
        {"camera_model": "FISHEYE"},
        {"threads": 0},
        {"min_registered_images": 1},
        {"max_ratio": 1.5},
    ):
        with pytest.raises(InputError):
            SfmConfig(**bad)


def test_load_reconstruction_errors(tmp_path):
    with pytest.raises(InputError, match="cannot read"):
        load_reconstruction(tmp_path)
    (tmp_path / "model.json").write_text(json.dumps({"format": "other"}))
    np.savez(tmp_path / "model.npz", counts=np.zeros(0))
    with pytest.raises(InputError, match="not a pomona SfM model"):
        load_reconstruction(tmp_path)
