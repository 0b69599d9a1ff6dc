"""Pinhole camera intrinsics, presets of common RGB-D sensors, back-projection and projection.

Camera frame is OpenCV's: x right, y down, z forward, metres. Pixel centres are at integer
coordinates: pixel ``(u, v)`` is column ``u``, row ``v``.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pomona.errors import InputError


@dataclass(frozen=True)
class CameraIntrinsics:
    """A pinhole camera without distortion (images are assumed undistorted).

    Attributes:
        width, height: image size in pixels.
        fx, fy: focal lengths in pixels.
        cx, cy: principal point in pixels (pixel centres at integer coordinates).
        cropped: a window of a larger image (:meth:`crop`); the plausibility checks of a whole
            camera (principal point inside the image, field of view) do not apply.
    """

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    cropped: bool = field(default=False, compare=False, repr=False)

    def __post_init__(self) -> None:
        vals = (self.fx, self.fy, self.cx, self.cy)
        if self.width <= 0 or self.height <= 0:
            raise InputError(
                f"intrinsics: image size must be positive, got {self.width}x{self.height}"
            )
        if not all(math.isfinite(v) for v in vals):
            raise InputError(f"intrinsics: fx, fy, cx, cy must be finite, got {vals}")
        if self.fx <= 0 or self.fy <= 0:
            raise InputError(
                f"intrinsics: focal lengths must be positive, got fx={self.fx} fy={self.fy}"
            )
        if self.cropped:
            return
        # A principal point outside the image, or a field of view under 1 degree or over 170
        # degrees, is not a camera anyone uses: it is a wrong file or a wrong unit. The image spans
        # [-0.5, W - 0.5] x [-0.5, H - 0.5] (pixel centres at integers).
        if not (-0.5 <= self.cx <= self.width - 0.5) or not (-0.5 <= self.cy <= self.height - 0.5):
            raise InputError(
                f"intrinsics: principal point ({self.cx:g}, {self.cy:g}) lies outside the "
                f"{self.width}x{self.height} image; do these intrinsics belong to this image?"
            )
        fov = 2 * math.degrees(math.atan(self.width / (2 * self.fx)))
        if not 1.0 <= fov <= 170.0:
            raise InputError(
                f"intrinsics: horizontal field of view {fov:.2f} deg is implausible "
                f"(fx={self.fx} px for width {self.width} px)"
            )

    @property
    def K(self) -> np.ndarray:
        """(3, 3) float64 camera matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @classmethod
    def from_K(cls, K: np.ndarray, width: int, height: int) -> CameraIntrinsics:
        K = np.asarray(K, dtype=float)
        if K.shape != (3, 3):
            raise InputError(f"intrinsics: camera matrix must be 3x3, got shape {K.shape}")
        return cls(int(width), int(height), K[0, 0], K[1, 1], K[0, 2], K[1, 2])

    def crop(self, x0: int, y0: int, width: int, height: int) -> CameraIntrinsics:
        """The camera of the window ``[x0, x0 + width) x [y0, y0 + height)`` of this image (its
        principal point may lie outside the window: ``cropped`` is set)."""
        return CameraIntrinsics(
            int(width), int(height), self.fx, self.fy, self.cx - x0, self.cy - y0, cropped=True
        )

    def scaled(self, width: int, height: int) -> CameraIntrinsics:
        """The same camera for an image resized to ``width`` x ``height``."""
        sx, sy = width / self.width, height / self.height
        # Pixel centres at integers: a resize maps u -> (u + 0.5) * s - 0.5.
        return CameraIntrinsics(
            width,
            height,
            self.fx * sx,
            self.fy * sy,
            (self.cx + 0.5) * sx - 0.5,
            (self.cy + 0.5) * sy - 0.5,
        )

    def check_image(self, shape: tuple[int, ...], what: str = "image") -> None:
        """Raise :class:`InputError` unless an image of ``shape`` (H, W[, C]) fits these intrinsics."""
        h, w = int(shape[0]), int(shape[1])
        if (w, h) != (self.width, self.height):
            raise InputError(
                f"{what} is {w}x{h} but the intrinsics are for {self.width}x{self.height}; "
                "give the intrinsics of this image (or a preset that matches it)"
            )

    # --- Open3D PinholeCameraIntrinsic JSON ------------------------------------------------
    def to_open3d_dict(self) -> dict:
        """Open3D's ``PinholeCameraIntrinsic`` JSON layout (``intrinsic_matrix`` column-major)."""
        return {
            "width": self.width,
            "height": self.height,
            "intrinsic_matrix": [float(v) for v in self.K.T.reshape(-1)],
        }

    @classmethod
    def from_open3d_dict(cls, d: dict) -> CameraIntrinsics:
        try:
            m = np.asarray(d["intrinsic_matrix"], dtype=float)
            w, h = int(d["width"]), int(d["height"])
        except (KeyError, TypeError, ValueError, OverflowError) as exc:
            raise InputError(
                "intrinsics JSON must have 'width', 'height' and a 9-number 'intrinsic_matrix' "
                f"(Open3D layout): {exc}"
            ) from exc
        if m.size != 9:
            raise InputError(f"intrinsics JSON: 'intrinsic_matrix' needs 9 numbers, got {m.size}")
        K = m.reshape(3, 3).T
        if not np.allclose(K[2], (0.0, 0.0, 1.0)) or abs(K[1, 0]) > 1e-9:
            raise InputError(
                "intrinsics JSON: 'intrinsic_matrix' is not a pinhole camera matrix in Open3D's "
                "column-major order [fx, 0, 0, 0, fy, 0, cx, cy, 1]"
                + (" (it looks row-major)" if np.allclose(m.reshape(3, 3)[2], (0, 0, 1)) else "")
            )
        return cls.from_K(K, w, h)

    # --- geometry -----------------------------------------------------------------------------
    def pixel_rays(self) -> np.ndarray:
        """(H, W, 3) float64 ray directions with z = 1 for every pixel."""
        u = np.arange(self.width, dtype=float)
        v = np.arange(self.height, dtype=float)
        uu, vv = np.meshgrid(u, v)
        return np.stack(
            [(uu - self.cx) / self.fx, (vv - self.cy) / self.fy, np.ones_like(uu)], axis=-1
        )

    def backproject(self, depth_m: np.ndarray, mask: np.ndarray | None = None) -> np.ndarray:
        """3D points (camera frame, metres) of the valid depth pixels.

        Args:
            depth_m: (H, W) float depth in metres along z; 0, NaN or inf mark missing returns.
            mask: optional (H, W) bool selecting pixels.

        Returns:
            (N, 3) float64 points, row-major pixel order over ``mask & valid``.
        """
        depth_m = np.asarray(depth_m, dtype=float)
        self.check_image(depth_m.shape, "depth image")
        valid = np.isfinite(depth_m) & (depth_m > 0)
        if mask is not None:
            valid &= np.asarray(mask, dtype=bool)
        v, u = np.nonzero(valid)
        return self.points_at(u, v, depth_m[v, u])

    def points_at(self, u: np.ndarray, v: np.ndarray, z: np.ndarray) -> np.ndarray:
        """(N, 3) camera-frame points (metres) of pixels (u, v) (N,) each at depth ``z`` (N,)."""
        return np.stack([(u - self.cx) / self.fx * z, (v - self.cy) / self.fy * z, z], axis=1)

    def project_point(self, point: np.ndarray) -> tuple[float, float]:
        """Pixel coordinates (u, v) of one camera-frame point (3,) (z must be > 0)."""
        x, y, z = (float(v) for v in point)
        return self.fx * x / z + self.cx, self.fy * y / z + self.cy

    def project(self, points: np.ndarray) -> np.ndarray:
        """(N, 2) pixel coordinates (u, v) of (N, 3) camera-frame points (z must be > 0)."""
        p = np.asarray(points, dtype=float).reshape(-1, 3)
        z = p[:, 2]
        return np.stack([self.fx * p[:, 0] / z + self.cx, self.fy * p[:, 1] / z + self.cy], axis=1)


# Colour-camera intrinsics of common sensors at their native colour resolution (depth registered to
# colour). Typical factory values; calibrate your own unit for best results.
PRESETS: dict[str, CameraIntrinsics] = {
    # Kinect v2 colour camera, 1920x1080 (libfreenect2 / iai_kinect2 typical calibration).
    "kinect_v2": CameraIntrinsics(1920, 1080, 1081.37, 1081.37, 959.5, 539.5),
    # Kinect v2 depth camera, 512x424 (time-of-flight, native depth resolution).
    "kinect_v2_depth": CameraIntrinsics(512, 424, 365.46, 365.46, 254.88, 205.40),
    # Azure Kinect colour camera at 1920x1080 (typical factory calibration).
    "azure_kinect": CameraIntrinsics(1920, 1080, 913.6, 913.4, 957.5, 548.6),
    # Intel RealSense D435 colour camera at 1920x1080 (typical factory calibration).
    "realsense_d435": CameraIntrinsics(1920, 1080, 1380.0, 1380.0, 959.5, 539.5),
    # RealSense D435 colour at 640x480.
    "realsense_d435_640": CameraIntrinsics(640, 480, 615.0, 615.0, 319.5, 239.5),
}


def load_intrinsics(spec: str | Path) -> CameraIntrinsics:
    """Intrinsics from a preset name (see :data:`PRESETS`) or an Open3D-layout JSON file."""
    return load_intrinsics_and_scale(spec)[0]


def load_intrinsics_and_scale(spec: str | Path) -> tuple[CameraIntrinsics, float | None]:
    """Intrinsics and the file's ``depth_scale`` (None for a preset or a file without one).

    Raises:
        InputError: an unknown preset (with the closest names), a missing or unreadable file,
            a file that is not Open3D's layout, a non-positive ``depth_scale``.
    """
    key = str(spec)
    if key in PRESETS:
        return PRESETS[key], None
    path = Path(spec)
    if not path.exists():
        import difflib

        close = difflib.get_close_matches(key.lower(), PRESETS, n=2, cutoff=0.5)
        hint = f"; did you mean {' or '.join(close)}?" if close else ""
        raise InputError(
            f"intrinsics '{spec}' is neither a preset ({', '.join(sorted(PRESETS))}) nor an "
            f"existing file{hint}"
        )
    try:
        d = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise InputError(f"cannot read intrinsics file {path}: {exc}") from exc
    if not isinstance(d, dict):
        raise InputError(f"intrinsics file {path} must hold a JSON object")
    try:
        intr = CameraIntrinsics.from_open3d_dict(d)
    except InputError as exc:
        raise InputError(f"intrinsics file {path}: {exc}") from exc
    if d.get("depth_scale") is None:
        return intr, None
    try:
        scale = float(d["depth_scale"])
    except (TypeError, ValueError) as exc:
        raise InputError(f"intrinsics file {path}: depth_scale must be a number: {exc}") from exc
    if not (scale > 0 and math.isfinite(scale)):
        raise InputError(f"intrinsics file {path}: depth_scale must be positive, got {scale}")
    return intr, scale


def save_intrinsics(
    intr: CameraIntrinsics, path: str | Path, depth_scale: float | None = None
) -> None:
    """Write Open3D-layout intrinsics JSON (plus ``depth_scale``, units per metre, if given)."""
    d = intr.to_open3d_dict()
    if depth_scale is not None:
        d["depth_scale"] = float(depth_scale)
    Path(path).write_text(json.dumps(d, indent=2))
