"""Raw frames of any calibrated colour + depth rig registered into a pomona RGB-D sequence.

A Kinect v2 (libfreenect2 or the Kinect SDK), an Orbbec or a home-made rig saves colour images and
depth images each in its own camera's geometry. Given the rig's calibration (a JSON file: both
cameras' matrices and OpenCV distortion coefficients, and the depth camera's pose in the colour
camera's frame, e.g. from ``cv2.stereoCalibrate``), :func:`register_folder` writes the pomona
layout: each colour image undistorted to a pinhole camera, its depth registered to it
(:mod:`pomona.registration`), and the colour camera's ``intrinsics.json``::

    {"color": {"width": 1920, "height": 1080, "fx": 1060.7, "fy": 1060.4, "cx": 959.5, "cy": 539.5,
               "distortion": [0.045, -0.061, 0.0, 0.0, 0.016]},
     "depth": {"width": 512, "height": 424, "fx": 365.5, "fy": 365.5, "cx": 255.6, "cy": 205.2,
               "distortion": [0.093, -0.273, 0.0, 0.0, 0.096]},
     "depth_to_color": {"rotation": [1, 0, 0, 0, 1, 0, 0, 0, 1], "translation_m": [0.052, 0, 0]},
     "depth_scale": 1000}

``distortion`` is OpenCV's ``k1, k2, p1, p2[, k3[, k4, k5, k6]]`` (missing ones 0); the rotation
is row-major, ``x_color = R x_depth + t``; ``depth_scale`` is the raw depth's units per metre
(1000: millimetres). The raw folder holds ``color/NAME.png|jpg`` and ``depth/NAME.png|tif|npy``.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pomona.errors import InputError
from pomona.io.rgbd import (
    ExtractedRecording,
    check_depth_scale,
    read_color,
    read_depth,
    write_color_png,
    write_depth_png,
    write_intrinsics,
)
from pomona.registration import LensCamera, Registration

__all__ = ["Rig", "read_rig", "register_folder"]

_COLOR_SUFFIXES = (".png", ".jpg", ".jpeg")
_DEPTH_SUFFIXES = (".png", ".tif", ".tiff", ".npy")


@dataclass(frozen=True)
class Rig:
    """A calibrated colour + depth rig: the two cameras (the colour one at the rig's origin,
    the depth one posed in it) and the raw depth's units per metre."""

    color: LensCamera
    depth: LensCamera
    depth_scale: float


def _camera(d: dict, which: str) -> LensCamera:
    try:
        w, h = int(d["width"]), int(d["height"])
        fx, fy, cx, cy = (float(d[k]) for k in ("fx", "fy", "cx", "cy"))
        dist = [float(v) for v in d.get("distortion", [])]
    except (KeyError, TypeError, ValueError) as exc:
        raise InputError(
            f"rig calibration: the {which} camera needs width, height, fx, fy, cx, cy and "
            f"optionally distortion ({exc!r})"
        ) from exc
    if len(dist) not in (0, 4, 5, 8):
        raise InputError(
            f"rig calibration: the {which} camera's distortion has {len(dist)} coefficients; "
            "OpenCV's k1, k2, p1, p2[, k3[, k4, k5, k6]] has 4, 5 or 8"
        )
    if not (w > 0 and h > 0 and fx > 0 and fy > 0) or not all(
        map(math.isfinite, (fx, fy, cx, cy, *dist))
    ):
        raise InputError(f"rig calibration: the {which} camera's numbers make no sense")
    matrix = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    return LensCamera(matrix, np.array(dist + [0.0] * (8 - len(dist))), w, h)


def read_rig(path: str | Path) -> Rig:
    """The rig calibration JSON at ``path`` (module docstring); :class:`InputError` for a file
    that is missing, not JSON, incomplete, or whose rotation is not one."""
    path = Path(path)
    try:
        d = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise InputError(f"cannot read rig calibration {path}: {exc}") from exc
    if not isinstance(d, dict) or not {"color", "depth", "depth_to_color"} <= set(d):
        raise InputError(f"rig calibration {path} needs color, depth and depth_to_color")
    color = _camera(d["color"], "color")
    depth = _camera(d["depth"], "depth")
    try:
        rot = np.asarray(d["depth_to_color"]["rotation"], float).reshape(3, 3)
        trans = np.asarray(d["depth_to_color"]["translation_m"], float).reshape(3)
    except (KeyError, TypeError, ValueError) as exc:
        raise InputError(
            f"rig calibration {path}: depth_to_color needs rotation (9, row-major) and "
            f"translation_m (3) ({exc!r})"
        ) from exc
    if not np.allclose(rot @ rot.T, np.eye(3), atol=1e-4) or np.linalg.det(rot) < 0:
        raise InputError(f"rig calibration {path}: depth_to_color's rotation is not a rotation")
    if np.linalg.norm(trans) > 1.0:
        raise InputError(
            f"rig calibration {path}: the cameras are {np.linalg.norm(trans):.1f} m apart; "
            "translation_m is in metres"
        )
    # The colour camera is the rig's frame; the depth camera is posed in it: x_d = R^T (x_c - t).
    depth = LensCamera(
        depth.matrix, depth.distortion, depth.width, depth.height,
        rotation=rot.T, translation=-rot.T @ trans,
    )  # fmt: skip
    scale = check_depth_scale(d.get("depth_scale", 1000.0), f"{path}: depth_scale")
    return Rig(color, depth, scale)


def _frames(raw: Path) -> list[tuple[str, Path, Path]]:
    """(name, colour file, depth file) of the raw folder's frames that have both, by name."""
    pick = {}
    for sub, suffixes in (("color", _COLOR_SUFFIXES), ("depth", _DEPTH_SUFFIXES)):
        folder = raw / sub
        if not folder.is_dir():
            raise InputError(f"raw rig folder {raw} has no {sub}/ folder")
        pick[sub] = {p.stem: p for p in sorted(folder.iterdir()) if p.suffix.lower() in suffixes}
    names = sorted(set(pick["color"]) & set(pick["depth"]))
    if not names:
        raise InputError(f"{raw}: no frame has both color/NAME and depth/NAME")
    return [(n, pick["color"][n], pick["depth"][n]) for n in names]


def register_folder(
    raw: str | Path,
    rig: Rig,
    out: str | Path,
    *,
    progress: Callable[[int, int, str], None] | None = None,
) -> ExtractedRecording:
    """Register a raw folder's frames (module docstring) into the sequence folder ``out``;
    frames already there are not done again. Raises :class:`InputError` for a missing folder, a
    frame that cannot be read or whose size is not its camera's."""
    raw, out = Path(raw), Path(out)
    frames = _frames(raw)
    reg = Registration(rig.depth, rig.color)
    cam = reg.camera
    out.mkdir(parents=True, exist_ok=True)
    write_intrinsics(out, cam, depth_scale=1000.0)
    written = reused = 0
    for k, (name, c_file, d_file) in enumerate(frames, start=1):
        c_path, d_path = out / "color" / f"{name}.png", out / "depth" / f"{name}.png"
        if c_path.is_file() and d_path.is_file():
            reused += 1
        else:
            color = read_color(c_file)
            depth_m = read_depth(d_file, rig.depth_scale)
            for what, img, c in (("colour", color, rig.color), ("depth", depth_m, rig.depth)):
                if img.shape[:2] != (c.height, c.width):
                    raise InputError(
                        f"{name}: the {what} image is {img.shape[1]}x{img.shape[0]}, its camera "
                        f"{c.width}x{c.height}"
                    )
            rgb, registered = reg(color, depth_m)
            write_color_png(c_path, rgb)
            write_depth_png(d_path, registered, 1000.0)
            written += 1
        if progress is not None:
            progress(k, len(frames), name)
    return ExtractedRecording(out, tuple(n for n, *_ in frames), written, reused, cam, 1000.0)
