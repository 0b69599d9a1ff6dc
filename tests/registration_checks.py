"""Checks shared by the registration tests (Azure Kinect recordings, calibrated rigs): a frame
extracted from a synthetic capture (:mod:`pomona.synth.k4a`) against the colour camera's own
render of the scene."""

from __future__ import annotations

import cv2
import numpy as np

from pomona.registration import LensCamera, depth_rays, depth_to_color, register_depth


def area8(x: np.ndarray) -> np.ndarray:
    """8x8-pixel means (what blur and JPEG leave alone)."""
    return cv2.resize(x.astype(np.float32), None, fx=1 / 8, fy=1 / 8, interpolation=cv2.INTER_AREA)


def check_registered(ref, frame, d_cam: LensCamera, c_cam: LensCamera) -> None:
    """``ref`` (a loaded pomona frame) holds ``frame``'s scene as the colour camera's pinhole
    sees it: depth wherever the depth camera sees, at the surface; the colour undistorted."""
    d, t = ref.depth_m, frame.depth_true
    # Where the depth camera sees (its field of view, less parallax shadows), depth lands ...
    rot, trans = depth_to_color(d_cam, c_cam)
    flat = np.full((d_cam.height, d_cam.width), 1.5)
    fov = register_depth(flat, depth_rays(d_cam), rot, trans, c_cam.pinhole()) > 0
    fov = cv2.erode(fov.astype(np.uint8), np.ones((61, 61), np.uint8)).astype(bool)
    seen = frame.seen & fov
    assert seen.sum() > 0.4 * seen.size
    assert np.count_nonzero(seen & (d > 0)) / np.count_nonzero(seen) > 0.98
    # ... where the surface is (within a pixel's footprint at silhouettes).
    err = np.abs(d - t)[seen & (d > 0)] * 1000
    assert np.median(err) < 1.5
    assert np.mean(err < 10) > 0.95
    # The colour is the pinhole camera's: away from the borders (the raw image covers less),
    # the undistorted image is the truth's to JPEG noise; the raw one is a few pixels off.
    undist = np.abs(area8(ref.color) - area8(frame.color_true))[18:72, 32:128].mean()
    raw = np.abs(area8(frame.color_raw) - area8(frame.color_true))[18:72, 32:128].mean()
    assert undist < 0.6 < 2.0 < raw
