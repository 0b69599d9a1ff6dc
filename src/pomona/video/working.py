"""The working resolution of the video road's fruit stages: a segmenter's masks made, joined and
sized on keyframes resized to a reference size, whatever the size the phone filmed at.

The pixel settings that describe a segmenter's masks (the colour segmenter's smoothing and
morphology are fractions of the image, so its masks' errors grow with the image; the association's
ray gate, the circle and sphere cuts' tolerances and least areas, the outline fit's bleed cut and
misfit reference, the mask-edge error, the colour-edge snap's search) were all chosen on 640x360
video. Rather than scale each, the keyframes are resized (:data:`cv2.INTER_AREA`) so that their
shorter side is :func:`working_size`'s ``short_side_px`` and the camera with them
(:meth:`pomona.camera.CameraIntrinsics.scaled`; a resize maps a pixel ``u`` to
``(u + 0.5) * s - 0.5``): the masks, the association and the outline fits then see the images their
settings were chosen on. The SfM, the markers and the reference ball use the full frames; the
instances are brought back to the full size (:func:`full_size_instances`) for what the user sees.
An option of the road (:attr:`pomona.pipelines.video.VideoConfig.working_short_px`, off by
default: it trades the full frames' sizing precision for the settings' scale).
"""

from __future__ import annotations

from dataclasses import replace

import cv2
import numpy as np

from pomona.errors import InputError
from pomona.video.crops import CropInstance
from pomona.video.sfm import Reconstruction

__all__ = ["full_size_instances", "resize_image", "working_reconstruction", "working_size"]


def working_size(width: int, height: int, short_side_px: int | None) -> tuple[int, int] | None:
    """``(width, height)`` of the working image of a ``width`` x ``height`` keyframe: its shorter
    side ``short_side_px``, the aspect kept (rounded to whole pixels); None when the keyframe is
    no larger (or ``short_side_px`` is None: full resolution)."""
    if short_side_px is None:
        return None
    if int(short_side_px) < 16:
        raise InputError(
            f"the working resolution's shorter side must be >= 16 px, got {short_side_px}"
        )
    short = min(width, height)
    if short <= short_side_px:
        return None
    s = short_side_px / short
    return max(1, round(width * s)), max(1, round(height * s))


def resize_image(image: np.ndarray, size: tuple[int, int] | None) -> np.ndarray:
    """``image`` (H, W[, C]) resized to ``size`` ``(width, height)`` by area averaging; itself
    when ``size`` is None or its own."""
    if size is None or (image.shape[1], image.shape[0]) == tuple(size):
        return image
    return cv2.resize(image, tuple(size), interpolation=cv2.INTER_AREA)


def working_reconstruction(rec: Reconstruction, size: tuple[int, int] | None) -> Reconstruction:
    """``rec`` with its camera (and its images' observation pixels) for keyframes resized to
    ``size`` ``(width, height)``: the same poses, points and distortion (the distortion acts on
    normalised coordinates); ``point_error`` stays in the full frames' pixels. ``rec`` itself
    when ``size`` is None."""
    if size is None:
        return rec
    c = rec.intrinsics
    sx, sy = size[0] / c.width, size[1] / c.height
    gain = np.array([sx, sy])
    obs = {n: (np.asarray(uv, float) + 0.5) * gain - 0.5 for n, uv in rec.observations.items()}
    return replace(rec, intrinsics=c.scaled(*size), observations=obs)


def full_size_instances(
    instances: tuple[CropInstance, ...], shape: tuple[int, int]
) -> tuple[CropInstance, ...]:
    """Working-resolution ``instances`` brought back to an image of ``shape`` ``(H, W)``: each
    mask resized (bilinear, kept where at least half) over its own box and a pixel round it,
    as a resize of the whole frame maps it (``cv2.resize``, the image's border replicated);
    instances that vanish are dropped."""
    out = []
    for inst in instances:
        h, w = inst.shape
        ky, kx = shape[0] / h, shape[1] / w
        y0, x0 = inst.origin
        ch, cw = inst.crop.shape
        pad = np.zeros((ch + 2, cw + 2), np.float32)
        pad[1:-1, 1:-1] = inst.crop
        # at the image's border the mask goes on out of the picture (as a resize replicates it)
        if y0 == 0:
            pad[0] = pad[1]
        if x0 == 0:
            pad[:, 0] = pad[:, 1]
        if y0 + ch == h:
            pad[-1] = pad[-2]
        if x0 + cw == w:
            pad[:, -1] = pad[:, -2]
        # the full-size box of the padded crop, whole pixels
        v0, u0 = int(np.floor((y0 - 1) * ky)), int(np.floor((x0 - 1) * kx))
        v1, u1 = int(np.ceil((y0 + ch + 1) * ky)), int(np.ceil((x0 + cw + 1) * kx))
        v0, u0, v1, u1 = max(v0, 0), max(u0, 0), min(v1, shape[0]), min(u1, shape[1])
        # full pixel U -> working (U + 0.5) / k - 0.5, in the padded crop's coordinates
        m = np.array(
            [
                [1 / kx, 0.0, (u0 + 0.5) / kx - 0.5 - (x0 - 1)],
                [0.0, 1 / ky, (v0 + 0.5) / ky - 0.5 - (y0 - 1)],
            ]
        )
        big = cv2.warpAffine(
            pad,
            m,
            (u1 - u0, v1 - v0),
            flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
            borderMode=cv2.BORDER_CONSTANT,
            borderValue=0.0,
        )
        crop = big >= 0.5
        if crop.any():
            out.append(CropInstance.from_crop(crop, (v0, u0), shape, inst.score, inst.label))
    return tuple(out)
