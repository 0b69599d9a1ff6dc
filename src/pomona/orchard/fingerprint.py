"""A tree's fingerprint: the content digests of every input file its road reads and the settings
it runs with, so that a rerun repeats a tree only when one of them changed.

The same digests as the per-frame and per-stage reuse (:func:`pomona.io.stage_cache.file_digest`
of each file's bytes, :func:`~pomona.io.stage_cache.key_digest` of the whole); file names are
relative to the tree's path, so an orchard moved to another mount keeps its fingerprints.
"""

from __future__ import annotations

from pathlib import Path

from pomona import __version__
from pomona.io.stage_cache import file_digest
from pomona.orchard.manifest import TreeSpec

__all__ = ["input_digests", "input_files", "tree_key"]


def input_files(spec: TreeSpec) -> list[Path]:
    """The files of ``spec.path`` its road reads, sorted: a recording or video file itself; an
    RGB-D sequence's ``color/``, ``depth/`` and ``intrinsics.json``; an image folder's images
    (not truth files, annotations or anything else beside them)."""
    from pomona.video.frames import IMAGE_SUFFIXES

    p = spec.path
    if p.is_file():
        return [p]
    if spec.road == "rgbd":
        files = [f for d in ("color", "depth") for f in sorted((p / d).iterdir()) if f.is_file()]
        intr = p / "intrinsics.json"
        return files + ([intr] if intr.is_file() else [])
    return sorted(f for f in p.iterdir() if f.is_file() and f.suffix.lower() in IMAGE_SUFFIXES)


def input_digests(spec: TreeSpec) -> dict[Path, str]:
    """The :func:`~pomona.io.stage_cache.file_digest` of each of :func:`input_files`, by path
    (reads every input once; the tree's run takes them for its frames' fingerprints)."""
    return {f: file_digest(f) for f in input_files(spec)}


def tree_key(spec: TreeSpec, settings: dict, digests: dict[Path, str] | None = None) -> dict:
    """Everything that decides a tree's results: its input files' digests (by name relative to
    its path; ``digests``: its :func:`input_digests`, made here when not given), its intrinsics
    file's digest (or preset), its own settings, the batch's ``settings`` (JSON-able) and
    pomona's version."""
    root = spec.path if spec.path.is_dir() else spec.path.parent
    digests = input_digests(spec) if digests is None else digests
    files = {f.relative_to(root).as_posix(): d for f, d in digests.items()}
    intr = spec.intrinsics
    if intr is not None and Path(intr).is_file():
        intr = {"file": Path(intr).name, "sha256": file_digest(intr)}
    return {
        "road": spec.road,
        "inputs": files,
        "intrinsics": intr,
        "depth_scale": spec.depth_scale,
        "marker_size_m": spec.marker_size_m,
        "settings": settings,
        "version": __version__,
    }
