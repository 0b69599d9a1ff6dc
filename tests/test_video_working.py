"""The video road's working resolution: keyframes, camera and masks resized together."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from pomona.camera import CameraIntrinsics
from pomona.errors import InputError
from pomona.video.crops import CropInstance
from pomona.video.sfm import Reconstruction
from pomona.video.undistort import undistorter
from pomona.video.working import (
    full_size_instances,
    resize_image,
    working_reconstruction,
    working_size,
)


def test_working_size_keeps_the_aspect_and_leaves_small_frames_alone():
    assert working_size(1920, 1080, 360) == (640, 360)
    assert working_size(1080, 1920, 360) == (360, 640)
    assert working_size(4032, 3024, 360) == (480, 360)
    assert working_size(640, 360, 360) is None
    assert working_size(1920, 1080, None) is None
    with pytest.raises(InputError, match="shorter side"):
        working_size(1920, 1080, 8)


@pytest.mark.parametrize("shape", [(1080, 1920), (540, 960), (1000, 1777)])
def test_full_size_instances_are_a_resize_of_the_whole_frame(shape):
    rng = np.random.default_rng(3)
    for _ in range(6):
        m = np.zeros((360, 640), np.uint8)
        centre = (int(rng.integers(0, 640)), int(rng.integers(0, 360)))
        cv2.circle(m, centre, int(rng.integers(3, 40)), 1, -1)
        cv2.circle(m, (639, 359), 12, 1, -1)  # one against the image's corner
        inst = CropInstance.from_mask(m > 0, 0.7, "apple")
        (big,) = full_size_instances((inst,), shape)
        ref = cv2.resize(m.astype(np.float32), shape[::-1], interpolation=cv2.INTER_LINEAR) >= 0.5
        assert big.shape == shape and big.score == 0.7 and big.label == "apple"
        assert np.array_equal(big.mask, ref)


def _rec(width: int, height: int, dist=(0.0, 0.0, 0.0, 0.0, 0.0)) -> Reconstruction:
    f = 0.77 * width
    cam = CameraIntrinsics(width, height, f, f, width / 2 - 0.5, height / 2 - 0.5)
    pose = np.hstack([np.eye(3), np.zeros((3, 1))])
    pts = np.array([[0.1, -0.05, 1.5], [-0.2, 0.1, 2.0]])
    rec = Reconstruction(
        ("a",), ("a",), {"a": pose}, cam, "OPENCV", np.asarray(dist, float), pts,
        np.zeros(2), np.zeros((2, 3), np.uint8), {}, {"a": np.arange(2)},
    )  # fmt: skip
    return Reconstruction(**{**rec.__dict__, "observations": {"a": rec.project("a", pts)}})


def test_working_reconstruction_sees_its_points_where_the_resized_frame_shows_them():
    full = _rec(1920, 1080, dist=(-0.08, 0.02, 0.0, 0.0, 0.0))
    small = working_reconstruction(full, (640, 360))
    uv_full = full.project("a", full.points)
    uv_small = small.project("a", small.points)
    assert np.allclose(uv_small, (uv_full + 0.5) / 3 - 0.5, atol=1e-9)
    assert np.allclose(small.observations["a"], uv_small, atol=1e-9)
    assert np.allclose(small.undistort(small.observations["a"]), full.undistort(uv_full))
    assert working_reconstruction(full, None) is full


def test_the_undistorter_of_the_working_camera_takes_full_frames():
    full = _rec(1920, 1080, dist=(-0.08, 0.02, 0.0, 0.0, 0.0))
    small = working_reconstruction(full, (640, 360))
    img = np.zeros((1080, 1920, 3), np.uint8)
    cv2.circle(img, (1500, 300), 60, (200, 30, 20), -1)
    out = undistorter(small).image(img)
    assert out.shape == (360, 640, 3)
    # the same as undistorting the frame resized by hand
    ref = undistorter(small).image(resize_image(img, (640, 360)))
    assert np.array_equal(out, ref)
    # the disc lies where the full camera's undistortion puts it, resized
    big = resize_image(undistorter(full).image(img), (640, 360))
    for a in (out, big):
        assert (a[..., 0] > 100).sum() > 1000
    c_out = np.argwhere(out[..., 0] > 100).mean(axis=0)
    c_big = np.argwhere(big[..., 0] > 100).mean(axis=0)
    assert np.allclose(c_out, c_big, atol=0.3)


@pytest.mark.parametrize(
    "flag, short", [([], None), (["--working-px", "0"], None), (["--working-px", "360"], 360)]
)
def test_the_working_resolution_flag(flag, short):
    from pomona.cli.main import build_parser
    from pomona.cli.video import config_from_args

    args = build_parser().parse_args(["video", "clip.mp4", "--out", "o", *flag])
    assert config_from_args(args).working_short_px == short


def test_a_working_resolution_too_small_is_an_input_error():
    from pomona.cli.main import build_parser
    from pomona.cli.video import config_from_args

    args = build_parser().parse_args(["video", "clip.mp4", "--out", "o", "--working-px", "8"])
    with pytest.raises(InputError, match="--working-px"):
        config_from_args(args)


def _scene(scale: int) -> np.ndarray:
    """A leafy background with five apples (two touching), drawn at ``scale`` x 640x360."""
    rng = np.random.default_rng(11)
    img = np.zeros((360 * scale, 640 * scale, 3), np.uint8)
    img[:] = (60, 110, 45)
    for _ in range(120):
        c = (int(rng.integers(0, 640)) * scale, int(rng.integers(0, 360)) * scale)
        ax = (int(rng.integers(4, 12)) * scale, int(rng.integers(2, 5)) * scale)
        g = int(rng.integers(70, 150))
        cv2.ellipse(img, c, ax, float(rng.uniform(0, 180)), 0, 360, (40, g, 35), -1, cv2.LINE_AA)
    for x, y, r in [(120, 90, 14), (300, 200, 11), (331, 200, 12), (500, 80, 16), (560, 300, 10)]:
        cv2.circle(img, (x * scale, y * scale), r * scale, (190, 30, 35), -1, cv2.LINE_AA)
    return img


def test_a_frame_filmed_larger_gives_the_instances_of_its_working_size(tmp_path):
    from pomona.io.rgbd import write_color_png
    from pomona.io.stage_cache import file_digest
    from pomona.pipelines.video import VideoConfig, segment_keyframes
    from pomona.video.result import Keyframes

    found = {}
    for scale in (1, 3):
        write_color_png(tmp_path / f"f{scale}.png", _scene(scale))
    for scale, short in ((1, 360), (3, 360), (3, None)):
        kf = Keyframes(("f",), (0,), tmp_path, (f"f{scale}.png",), 1, {},
                       (file_digest(tmp_path / f"f{scale}.png"),))  # fmt: skip
        cfg = VideoConfig(working_short_px=short)
        insts, _ = segment_keyframes(kf, cfg, tmp_path / f"out{scale}{short}")
        found[scale, short] = sorted(insts["f"], key=lambda i: tuple(i.origin))
    small, large, full = found[1, 360], found[3, 360], found[3, None]
    assert len(small) == len(large) >= 4
    for a, b in zip(small, large, strict=True):
        assert b.shape == (360, 640)
        inter = np.count_nonzero(a.mask & b.mask)
        assert inter / np.count_nonzero(a.mask | b.mask) > 0.9
    # without the working resolution the masks are the full frame's
    assert all(i.shape == (1080, 1920) for i in full)
