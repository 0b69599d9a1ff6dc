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
(1000: millimetres); an optional ``depth_offset_m`` is added to every valid raw depth (a
time-of-flight camera's calibrated range offset). The raw folder holds ``color/NAME.png|jpg`` and
``depth/NAME.png|tif|npy``.

A Kinect v2 calibrated with iai_kinect2's ``kinect2_calibration`` needs no JSON: give the folder
of its ``calib_color.yaml``, ``calib_ir.yaml``, ``calib_pose.yaml`` (and ``calib_depth.yaml``)
instead (:func:`read_iai_kinect2`).
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import cv2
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

__all__ = ["Rig", "read_iai_kinect2", "read_rig", "register_folder"]

_COLOR_SUFFIXES = (".png", ".jpg", ".jpeg")
_DEPTH_SUFFIXES = (".png", ".tif", ".tiff", ".npy")


@dataclass(frozen=True)
class Rig:
    """A calibrated colour + depth rig: the two cameras (the colour one at the rig's origin,
    the depth one posed in it), the raw depth's units per metre and the range offset (metres)
    added to every valid depth."""

    color: LensCamera
    depth: LensCamera
    depth_scale: float
    depth_offset_m: float = 0.0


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


def _posed_depth(depth: LensCamera, rot, trans, where: str) -> LensCamera:
    """``depth`` posed in the colour camera's frame from ``x_color = rot x_depth + trans``
    (metres); :class:`InputError` where the rotation is not one or the cameras are a metre or
    more apart (a translation in millimetres)."""
    try:
        rot = np.asarray(rot, float).reshape(3, 3)
        trans = np.asarray(trans, float).reshape(3)
    except (TypeError, ValueError) as exc:
        raise InputError(
            f"rig calibration {where}: the depth camera's pose needs a rotation (9 numbers, "
            f"row-major) and a translation (3) ({exc!r})"
        ) from exc
    if (
        not np.isfinite(rot).all()
        or not np.allclose(rot @ rot.T, np.eye(3), atol=1e-4)
        or np.linalg.det(rot) < 0
    ):
        raise InputError(f"rig calibration {where}: the depth camera's rotation is not a rotation")
    if not np.isfinite(trans).all() or np.linalg.norm(trans) > 1.0:
        raise InputError(
            f"rig calibration {where}: the cameras are {np.linalg.norm(trans):.1f} m apart; "
            "the translation is in metres"
        )
    # The colour camera is the rig's frame; the depth camera is posed in it: x_d = R^T (x_c - t).
    return LensCamera(
        depth.matrix, depth.distortion, depth.width, depth.height,
        rotation=rot.T, translation=-rot.T @ trans,
    )  # fmt: skip


def read_rig(path: str | Path) -> Rig:
    """The rig calibration at ``path``: a JSON file (module docstring), or a folder of
    iai_kinect2 calibration files (:func:`read_iai_kinect2`); :class:`InputError` for a file
    that is missing, not JSON, incomplete, or whose rotation is not one."""
    path = Path(path)
    if path.is_dir():
        return read_iai_kinect2(path)
    try:
        d = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise InputError(f"cannot read rig calibration {path}: {exc}") from exc
    if not isinstance(d, dict) or not {"color", "depth", "depth_to_color"} <= set(d):
        raise InputError(f"rig calibration {path} needs color, depth and depth_to_color")
    color = _camera(d["color"], "color")
    depth = _camera(d["depth"], "depth")
    pose = d["depth_to_color"]
    if not isinstance(pose, dict) or not {"rotation", "translation_m"} <= set(pose):
        raise InputError(
            f"rig calibration {path}: depth_to_color needs rotation (9, row-major) and "
            "translation_m (3)"
        )
    depth = _posed_depth(depth, pose["rotation"], pose["translation_m"], str(path))
    scale = check_depth_scale(d.get("depth_scale", 1000.0), f"{path}: depth_scale")
    return Rig(color, depth, scale, _offset(d.get("depth_offset_m", 0.0), str(path)))


def _offset(value, where: str) -> float:
    """A depth offset in metres, checked: finite and under 10 cm (a calibration's range
    offset is millimetres; more is a unit mistake)."""
    try:
        off = float(value)
    except (TypeError, ValueError) as exc:
        raise InputError(f"rig calibration {where}: the depth offset must be a number") from exc
    if not (math.isfinite(off) and abs(off) < 0.1):
        raise InputError(
            f"rig calibration {where}: a depth offset of {off} m makes no sense (it is metres)"
        )
    return off


# iai_kinect2 writes no image sizes: those of the Kinect v2 its bridge serves.
KINECT2_COLOR_SIZE = (1920, 1080)
KINECT2_IR_SIZE = (512, 424)


def _opencv_yaml(path: Path, keys: tuple[str, ...]) -> dict:
    """The named nodes (matrices as arrays, numbers as floats) of an OpenCV FileStorage YAML."""
    if not path.is_file():
        raise InputError(f"iai_kinect2 calibration: {path} is missing")
    out = {}
    try:
        fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
        try:
            if not fs.isOpened():
                raise InputError(f"iai_kinect2 calibration: cannot read {path}")
            for key in keys:
                node = fs.getNode(key)
                if node.empty() or node.isNone():
                    raise InputError(f"iai_kinect2 calibration: {path} has no {key}")
                out[key] = node.real() if node.isReal() or node.isInt() else node.mat()
        finally:
            fs.release()
    except (cv2.error, SystemError) as exc:  # OpenCV's parser reports bad YAML either way
        raise InputError(f"iai_kinect2 calibration: cannot read {path}: {exc}") from exc
    bad = [k for k, v in out.items() if v is None]
    if bad:
        raise InputError(f"iai_kinect2 calibration: {path}'s {bad[0]} is not a matrix")
    return out


def _iai_camera(path: Path, size: tuple[int, int], which: str) -> LensCamera:
    d = _opencv_yaml(path, ("cameraMatrix", "distortionCoefficients"))
    k = np.asarray(d["cameraMatrix"], float)
    dist = np.asarray(d["distortionCoefficients"], float).ravel()
    if k.shape != (3, 3):
        raise InputError(f"iai_kinect2 calibration: {path}'s cameraMatrix is not 3x3")
    return _camera(
        {"width": size[0], "height": size[1], "fx": k[0, 0], "fy": k[1, 1],
         "cx": k[0, 2], "cy": k[1, 2], "distortion": dist.tolist()},
        which,
    )  # fmt: skip


def read_iai_kinect2(folder: str | Path) -> Rig:
    """A Kinect v2's calibration as iai_kinect2's ``kinect2_calibration`` writes it (OpenCV
    YAML, one serial number's folder): ``calib_color.yaml`` and ``calib_ir.yaml`` (each
    ``cameraMatrix``, ``distortionCoefficients``), ``calib_pose.yaml`` (``rotation``,
    ``translation``: ``x_color = R x_ir + t``, metres, as its bridge registers depth) and, if
    there, ``calib_depth.yaml`` (``depthShift``, millimetres added to every raw depth). The
    frames to register are the bridge's ``hd/image_color`` (1920x1080) and ``sd/image_depth``
    (512x424, millimetres), not their ``_rect`` versions: the bridge adds the depth shift only to
    its rectified and registered depth, so here it is added to the raw depth."""
    folder = Path(folder)
    color = _iai_camera(folder / "calib_color.yaml", KINECT2_COLOR_SIZE, "color")
    ir = _iai_camera(folder / "calib_ir.yaml", KINECT2_IR_SIZE, "depth")
    pose = _opencv_yaml(folder / "calib_pose.yaml", ("rotation", "translation"))
    depth = _posed_depth(ir, pose["rotation"], pose["translation"], str(folder))
    offset = 0.0
    if (folder / "calib_depth.yaml").is_file():
        shift = _opencv_yaml(folder / "calib_depth.yaml", ("depthShift",))["depthShift"]
        offset = _offset(float(np.asarray(shift).ravel()[0]) / 1000.0, str(folder))
    return Rig(color, depth, 1000.0, offset)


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
            if rig.depth_offset_m:
                shifted = np.maximum(depth_m + rig.depth_offset_m, 0.0)
                depth_m = np.where(depth_m > 0, shifted, 0.0).astype(np.float32)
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
