"""Frames in: a video file or a folder of images, and a first guess at the camera's intrinsics.

:func:`open_frames` opens either kind as a :class:`FrameSource`, which yields :class:`Frame` in
order and reads chosen frames again (:meth:`FrameSource.read`), so the keyframe pass can look at
every frame once and the later stages fetch only the keyframes at full resolution.

:func:`camera_guess` finds the intrinsics: from an Open3D-layout JSON file (the one the RGB-D road
reads), else from the EXIF focal length of the first image, else none (structure from motion then
calibrates one shared camera itself).

Frame names: ``frame_NNNNN`` (the frame index, 5 digits) for a video, the file's stem for a folder.
"""

from __future__ import annotations

import logging
import math
import re
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import cv2
import numpy as np

from pomona.camera import CameraIntrinsics, load_intrinsics
from pomona.errors import InputError

log = logging.getLogger(__name__)

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png")
"""Image files a folder source reads (case-insensitive)."""

# EXIF tags (TIFF/EXIF 2.3): the Exif sub-IFD and the focal-length tags inside it.
_EXIF_IFD = 0x8769
_ORIENTATION = 0x0112
_FOCAL_LENGTH = 0x920A
_FOCAL_35MM = 0xA405
_FOCAL_PLANE_XRES = 0xA20E
_FOCAL_PLANE_UNIT = 0xA210
_PIXEL_X_DIMENSION = 0xA002
# FocalPlaneResolutionUnit: millimetres per unit (2 inch, 3 cm; 4 mm and 5 um are common
# extensions).
_UNIT_MM = {2: 25.4, 3: 10.0, 4: 1.0, 5: 0.001}


@dataclass(frozen=True)
class Frame:
    """One frame.

    Attributes:
        index: position in the source, from 0.
        name: ``frame_NNNNN`` for a video, the image file's stem for a folder.
        image: (H, W, 3) uint8 RGB.
    """

    index: int
    name: str
    image: np.ndarray


def video_frame_name(index: int) -> str:
    """The name of a video's frame ``index``: ``frame_NNNNN``."""
    return f"frame_{int(index):05d}"


@dataclass(frozen=True)
class FrameSource:
    """An opened video or image folder (see :func:`open_frames`); iterate it for its frames.

    Attributes:
        kind: ``"video"`` or ``"folder"``.
        path: the video file or the folder.
        n_frames: number of frames (a video's is counted by decoding when its container's count
            does not hold).
        width, height: image size in pixels (every frame has it).
        fps: frames per second of a video (None for a folder or when the container has none).
        files: a folder's image files in frame order (empty for a video).
    """

    kind: Literal["video", "folder"]
    path: Path
    n_frames: int
    width: int
    height: int
    fps: float | None = None
    files: tuple[Path, ...] = ()

    def __len__(self) -> int:
        return self.n_frames

    @property
    def names(self) -> tuple[str, ...]:
        """Every frame's name, in order."""
        if self.kind == "folder":
            return tuple(p.stem for p in self.files)
        return tuple(video_frame_name(i) for i in range(self.n_frames))

    def __iter__(self) -> Iterator[Frame]:
        if self.kind == "folder":
            for i, p in enumerate(self.files):
                yield Frame(i, p.stem, self._read_image(p))
            return
        count = 0
        for i, image in _decode(self.path, self.height, self.width):
            count = i + 1
            yield Frame(i, video_frame_name(i), image)
        if count != self.n_frames:
            log.warning("%s: decoded %d frames, expected %d", self.path, count, self.n_frames)

    def read(self, indices: Iterable[int]) -> tuple[Frame, ...]:
        """The frames at ``indices`` (in the order given, repeats allowed).

        A video is decoded from its start up to the last index wanted (frames not wanted are only
        grabbed, not converted): seeking by frame number is not exact in every container.
        """
        wanted = [int(i) for i in indices]
        bad = [i for i in wanted if not 0 <= i < self.n_frames]
        if bad:
            raise InputError(
                f"{self.path}: frame indices {bad[:5]} are outside 0..{self.n_frames - 1}"
            )
        if self.kind == "folder":
            return tuple(
                Frame(i, self.files[i].stem, self._read_image(self.files[i])) for i in wanted
            )
        got = dict(_decode(self.path, self.height, self.width, set(wanted)))
        missing = sorted(set(wanted) - set(got))
        if missing:
            raise InputError(f"{self.path}: could not decode frames {missing[:5]} again")
        return tuple(Frame(i, video_frame_name(i), got[i]) for i in wanted)

    def _read_image(self, path: Path) -> np.ndarray:
        image = read_rgb(path)
        if image.shape[:2] != (self.height, self.width):
            raise InputError(
                f"image {path} is {image.shape[1]}x{image.shape[0]} but the folder's images are "
                f"{self.width}x{self.height}; every image of a folder must have one size"
            )
        return image


def open_frames(path: str | Path) -> FrameSource:
    """Open a video file (anything OpenCV's VideoCapture opens: .mp4, .mov, .avi, ...) or a folder
    of JPEG/PNG images (sorted by name in natural order: ``img2`` before ``img10``).

    Raises:
        InputError: the path does not exist; the video does not open or has no frames; the folder
            holds no images, two with one stem, or images of different sizes.
    """
    path = Path(path)
    if not path.exists():
        raise InputError(f"{path} does not exist: give a video file or a folder of JPEG/PNG images")
    if path.is_dir():
        return _open_folder(path)
    return _open_video(path)


def natural_key(name: str) -> list:
    """Sort key that orders the digit runs of a name by value (``a2`` < ``a10``)."""
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", name)]


def _open_folder(path: Path) -> FrameSource:
    files = sorted(
        (p for p in path.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES),
        key=lambda p: natural_key(p.name),
    )
    if not files:
        raise InputError(
            f"folder {path} holds no images ({', '.join(IMAGE_SUFFIXES)}); give a folder of "
            "JPEG/PNG frames or a video file"
        )
    stems: dict[str, Path] = {}
    for p in files:
        if p.stem in stems:
            raise InputError(
                f"folder {path}: {stems[p.stem].name} and {p.name} share the frame name "
                f"'{p.stem}'; keep one of them"
            )
        stems[p.stem] = p
    sizes = [_image_size(p) for p in files]
    odd = [(p, s) for p, s in zip(files, sizes, strict=True) if s != sizes[0]]
    if odd:
        p, (w, h) = odd[0]
        raise InputError(
            f"folder {path}: images of mixed sizes ({files[0].name} is {sizes[0][0]}x"
            f"{sizes[0][1]}, {p.name} is {w}x{h}, {len(odd)} differ); every frame must come "
            "from one camera at one resolution"
        )
    w, h = sizes[0]
    return FrameSource("folder", path, len(files), w, h, None, tuple(files))


def _image_size(path: Path) -> tuple[int, int]:
    """(width, height) of an image as decoded (EXIF orientation applied), from its header."""
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path) as im:
            w, h = im.size
            orientation = im.getexif().get(_ORIENTATION, 1)
    except (OSError, UnidentifiedImageError, SyntaxError) as exc:
        raise InputError(f"image {path} is not a readable JPEG/PNG: {exc}") from exc
    return (h, w) if orientation in (5, 6, 7, 8) else (w, h)


def read_rgb(path: Path) -> np.ndarray:
    """(H, W, 3) uint8 RGB of a JPEG/PNG file; InputError for an unreadable one."""
    try:
        data = np.fromfile(path, dtype=np.uint8)
    except OSError as exc:
        raise InputError(f"cannot read image {path}: {exc}") from exc
    img = cv2.imdecode(data, cv2.IMREAD_COLOR) if data.size else None
    if img is None:
        raise InputError(f"image {path} is not a readable JPEG/PNG (corrupt or truncated?)")
    return np.ascontiguousarray(img[:, :, ::-1])


def _capture(path: Path) -> cv2.VideoCapture:
    cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        raise InputError(
            f"video {path} does not open (not a video, corrupt, or a codec OpenCV lacks); "
            "convert it to H.264 .mp4 or give a folder of frames"
        )
    return cap


def _open_video(path: Path) -> FrameSource:
    cap = _capture(path)
    try:
        ok, first = cap.read()
        if not ok or first is None:
            raise InputError(f"video {path} has no frames (empty or unreadable stream)")
        height, width = first.shape[:2]
        fps = float(cap.get(cv2.CAP_PROP_FPS))
        n_container = round(cap.get(cv2.CAP_PROP_FRAME_COUNT))
        if n_container <= 0 or not _count_holds(cap, n_container):
            log.info("%s: container frame count %d does not hold; counting", path, n_container)
            n = _decode_count(path)
        else:
            n = n_container
    finally:
        cap.release()
    fps_ok = math.isfinite(fps) and fps > 0
    return FrameSource("video", path, n, width, height, fps if fps_ok else None)


def _count_holds(cap: cv2.VideoCapture, n: int) -> bool:
    """Whether frame ``n - 1`` decodes and is the last one (a cheap check of the container)."""
    if n == 1:
        cap.set(cv2.CAP_PROP_POS_FRAMES, 0)
    elif not cap.set(cv2.CAP_PROP_POS_FRAMES, n - 1):
        return False
    if not cap.grab() or round(cap.get(cv2.CAP_PROP_POS_FRAMES)) != n:
        return False
    return not cap.grab()


def _decode_count(path: Path) -> int:
    cap = _capture(path)
    n = 0
    try:
        while cap.grab():
            n += 1
    finally:
        cap.release()
    if n == 0:
        raise InputError(f"video {path} has no frames (empty or unreadable stream)")
    return n


def _decode(
    path: Path, height: int, width: int, only: set[int] | None = None
) -> Iterator[tuple[int, np.ndarray]]:
    """(index, (H, W, 3) uint8 RGB) of a video's frames in order (only those in ``only``)."""
    cap = _capture(path)
    last = max(only) if only else None
    try:
        i = 0
        while (last is None or i <= last) and cap.grab():
            if only is None or i in only:
                ok, bgr = cap.retrieve()
                if not ok or bgr is None:
                    raise InputError(f"video {path}: frame {i} does not decode")
                if bgr.shape[:2] != (height, width):
                    raise InputError(
                        f"video {path}: frame {i} is {bgr.shape[1]}x{bgr.shape[0]}, the first "
                        f"is {width}x{height}; a video must keep one resolution"
                    )
                yield i, np.ascontiguousarray(bgr[:, :, ::-1])
            i += 1
    finally:
        cap.release()


# --- intrinsics ---------------------------------------------------------------------------------
@dataclass(frozen=True)
class CameraGuess:
    """The camera's intrinsics as far as the input tells them.

    Attributes:
        intrinsics: pinhole camera of the frames (full resolution), or None when nothing tells it
            (structure from motion then self-calibrates one shared camera).
        source: ``"file"`` (an intrinsics file), ``"exif"`` (the first image's EXIF focal length;
            principal point at the image centre), ``"markers"`` (the focal length from ArUco
            markers in the keyframes, :mod:`pomona.video.calibrate`) or ``"none"``.
        note: one line saying how the intrinsics were found, or why none were.
    """

    intrinsics: CameraIntrinsics | None
    source: Literal["file", "exif", "markers", "none"]
    note: str


def camera_guess(source: FrameSource, intrinsics_path: str | Path | None = None) -> CameraGuess:
    """The intrinsics of ``source``'s frames: from ``intrinsics_path`` (an Open3D-layout JSON, or
    a preset name of :mod:`pomona.camera`), else the EXIF of a folder's first image
    (FocalLengthIn35mmFilm: ``fx = f35 / 36 mm * max(W, H)``; else FocalLength with
    FocalPlaneXResolution), else none.

    Raises:
        InputError: the file does not load, or it is for another image size than the frames'.
    """
    if intrinsics_path is not None:
        intr = load_intrinsics(intrinsics_path)
        if (intr.width, intr.height) != (source.width, source.height):
            raise InputError(
                f"intrinsics {intrinsics_path} are for {intr.width}x{intr.height} images but the "
                f"frames of {source.path} are {source.width}x{source.height}; give the intrinsics "
                "of this resolution (CameraIntrinsics.scaled converts a resized camera)"
            )
        return CameraGuess(intr, "file", f"intrinsics from {intrinsics_path}")
    if source.kind != "folder":
        return CameraGuess(
            None, "none", "a video carries no EXIF focal length: SfM self-calibrates the camera"
        )
    first = source.files[0]
    focal, how = _exif_focal_px(first, source.width, source.height)
    if focal is None:
        return CameraGuess(None, "none", f"{first.name}: {how}; SfM self-calibrates the camera")
    w, h = source.width, source.height
    try:
        intr = CameraIntrinsics(w, h, focal, focal, (w - 1) / 2.0, (h - 1) / 2.0)
    except InputError as exc:
        return CameraGuess(None, "none", f"{first.name}: EXIF focal length ignored ({exc})")
    return CameraGuess(intr, "exif", f"{first.name}: fx = fy = {focal:.1f} px from {how}")


def _exif_focal_px(path: Path, width: int, height: int) -> tuple[float | None, str]:
    """Focal length in pixels from an image's EXIF, and how it was found (or why not)."""
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path) as im:
            stored_w = im.size[0]
            exif = im.getexif().get_ifd(_EXIF_IFD)
    except (OSError, UnidentifiedImageError, SyntaxError) as exc:
        return None, f"EXIF unreadable ({exc})"
    f35 = _positive(exif.get(_FOCAL_35MM))
    if f35 is not None:
        return f35 / 36.0 * max(width, height), f"FocalLengthIn35mmFilm {f35:g} mm"
    f_mm = _positive(exif.get(_FOCAL_LENGTH))
    xres = _positive(exif.get(_FOCAL_PLANE_XRES))
    unit_mm = _UNIT_MM.get(int(exif.get(_FOCAL_PLANE_UNIT, 2) or 2))
    if f_mm is None:
        return None, "no EXIF focal length"
    if xres is None or unit_mm is None:
        return None, f"EXIF FocalLength {f_mm:g} mm but no sensor size (FocalPlaneXResolution)"
    px_per_mm = xres / unit_mm
    exif_w = _positive(exif.get(_PIXEL_X_DIMENSION))
    if exif_w is not None:
        px_per_mm *= stored_w / exif_w
    return f_mm * px_per_mm, f"FocalLength {f_mm:g} mm at {px_per_mm:.1f} px/mm on the sensor"


def _positive(value) -> float | None:
    try:
        v = float(value)
    except (TypeError, ValueError, ZeroDivisionError):
        return None
    return v if math.isfinite(v) and v > 0 else None
