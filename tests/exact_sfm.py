"""An SfM model without errors for the video road's tests: given poses, no points."""

from __future__ import annotations

import numpy as np

from pomona.camera import CameraIntrinsics
from pomona.video.sfm import Reconstruction


def exact_reconstruction(cam_from_world: dict, intrinsics: CameraIntrinsics) -> Reconstruction:
    """A :class:`Reconstruction` of every image in ``cam_from_world`` (name -> (3, 4)), pinhole
    ``intrinsics``, no distortion and no points."""
    names = tuple(cam_from_world)
    return Reconstruction(
        input_names=names,
        names=names,
        cam_from_world=dict(cam_from_world),
        intrinsics=intrinsics,
        camera_model="PINHOLE",
        dist_coeffs=np.zeros(5),
        points=np.zeros((0, 3)),
        point_error=np.zeros(0),
        colors=np.zeros((0, 3), np.uint8),
        observations={n: np.zeros((0, 2)) for n in names},
        point_index={n: np.zeros(0, np.int64) for n in names},
    )
