"""Open an RGB-D source: a recording (RealSense ``.bag``/``.db3``, Azure Kinect ``.mkv``),
its frames extracted into a sequence folder first (resumable), or a sequence folder (``color/``,
``depth/``, ``intrinsics.json``). ``pomona rgbd`` and the orchard's trees open theirs here."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from pomona.errors import InputError
from pomona.io.rgbd import ExtractedRecording, RGBDFrameRef, read_rgbd_sequence

__all__ = ["open_rgbd_source", "recording_extractor", "recording_frames"]

Progress = Callable[[int, int, str], None]


def recording_extractor(path: str | Path) -> Callable | None:
    """The ``extract_recording`` of the recording ``path`` names (:mod:`pomona.io.realsense`'s
    or :mod:`pomona.io.azure`'s, by its suffix), or None: ``path`` is not a recording."""
    from pomona.io import azure, realsense

    for reader in (realsense, azure):
        if reader.is_recording(path):
            return reader.extract_recording
    return None


def recording_frames(
    extract: Callable,
    path: str | Path,
    out_dir: str | Path,
    *,
    every: int = 1,
    max_frames: int | None = None,
    progress: Progress | None = None,
) -> tuple[list[RGBDFrameRef], ExtractedRecording]:
    """``(frames, extraction)``: the frames ``extract`` (an ``extract_recording``, or anything
    with its arguments and result) writes of ``path`` into the sequence folder ``out_dir``
    (every ``every``-th, at most ``max_frames``; ``progress(done, total, name)``), in order."""
    rec = extract(path, out_dir, every=every, max_frames=max_frames, progress=progress)
    wanted = set(rec.names)
    return [ref for ref in read_rgbd_sequence(rec.root) if ref.name in wanted], rec


def open_rgbd_source(
    path: str | Path,
    out_dir: str | Path,
    *,
    intrinsics: str | None = None,
    depth_scale: float | None = None,
    every: int = 1,
    max_frames: int | None = None,
    progress: Progress | None = None,
) -> tuple[list[RGBDFrameRef], ExtractedRecording | None]:
    """``(frames, extraction)`` of the source ``path``: a recording's frames extracted into
    ``out_dir/recording/`` (:func:`recording_frames`; ``every``, ``max_frames``, ``progress``
    as there), or a sequence folder's (extraction None), read with ``intrinsics`` (a JSON file
    or a preset name) and ``depth_scale`` (units per metre) in place of its own where given.

    Raises:
        InputError: a recording given ``intrinsics`` or ``depth_scale`` (it holds its own).
    """
    extract = recording_extractor(path)
    if extract is not None:
        if intrinsics or depth_scale is not None:
            raise InputError(
                f"{path}: a recording holds its own intrinsics and depth units; give neither"
            )
        out = Path(out_dir) / "recording"
        return recording_frames(
            extract, path, out, every=every, max_frames=max_frames, progress=progress
        )
    from pomona.camera import load_intrinsics_and_scale

    intr, file_scale = load_intrinsics_and_scale(intrinsics) if intrinsics else (None, None)
    scale = depth_scale if depth_scale is not None else file_scale
    return list(read_rgbd_sequence(path, intrinsics=intr, depth_scale=scale)), None
