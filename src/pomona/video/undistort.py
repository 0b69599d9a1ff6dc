"""Keyframes of a distorted camera mapped onto the pinhole camera of the same matrix, so that the
fruit stages (association, outlines, dense matching) see pinhole images; a keyframe of another
size than the camera's (the full frame of a camera at the working resolution,
:mod:`pomona.video.working`) is resized to it first."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from pomona.video.sfm import Reconstruction
from pomona.video.working import resize_image


@dataclass(frozen=True)
class Undistort:
    """Maps a distorted keyframe onto the pinhole camera of the same matrix (``size``: the
    camera's ``(width, height)``; None: images are taken at their own size)."""

    maps: tuple[np.ndarray, np.ndarray] | None
    size: tuple[int, int] | None = None

    def image(self, img: np.ndarray, nearest: bool = False) -> np.ndarray:
        img = resize_image(img, self.size)
        if self.maps is None:
            return img
        interp = cv2.INTER_NEAREST if nearest else cv2.INTER_LINEAR
        return cv2.remap(img, *self.maps, interp)

    def mask(self, m: np.ndarray) -> np.ndarray:
        return self.image(m.astype(np.uint8), nearest=True) > 0


def undistorter(rec: Reconstruction) -> Undistort:
    """What maps the keyframes of ``rec`` onto its pinhole camera (nothing without distortion)."""
    c = rec.intrinsics
    if not np.any(rec.dist_coeffs):
        return Undistort(None, (c.width, c.height))
    maps = cv2.initUndistortRectifyMap(
        c.K, rec.dist_coeffs, None, c.K, (c.width, c.height), cv2.CV_32FC1
    )
    return Undistort(maps, (c.width, c.height))
