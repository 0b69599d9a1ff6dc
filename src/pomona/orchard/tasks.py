"""One tree as one task: its road run into ``OUT/trees/KEY/``, resumable, its completion marked
last.

A tree's folder holds the road's usual outputs (``pomona rgbd``'s or ``pomona video``'s) and two
files of its own::

    started.json   the tree's key (:func:`pomona.orchard.fingerprint.tree_key`) when its run began
    tree.json      its completion marker: the key and what the orchard tables need (its distinct
                   fruits, frames, time), written atomically after everything else

A tree is complete only when ``tree.json`` holds the key of its present inputs and settings; a
task that finds it so does nothing more. Otherwise the marker is removed first, so that nothing
an unfinished run wrote (a worker lost mid-tree) is taken for a result; a run whose
``started.json`` holds the same key resumes from the frames it finished (the road's per-frame
reuse), one with another key (changed inputs) processes every frame again.

:func:`run_tree` runs inside a Dask worker (or anywhere): frames one by one (``jobs=1``), since
a worker process may not fork a pool of its own. A tree that fails is an outcome (its error
said), not an exception; an ``OSError`` (storage) is raised, for Dask's retries.
"""

from __future__ import annotations

import dataclasses
import logging
import os
import socket
import time
from dataclasses import dataclass, field
from pathlib import Path

from pomona.errors import InputError, PomonaError
from pomona.io.stage_cache import load_stage, store_stage
from pomona.orchard.fingerprint import input_digests, tree_key
from pomona.orchard.manifest import TreeSpec
from pomona.pipelines.rgbd import RGBDConfig
from pomona.pipelines.video import VideoConfig
from pomona.records import one_per_fruit
from pomona.rgbd.track import TrackOptions

__all__ = ["FRUIT_FIELDS", "OrchardSettings", "TreeOutcome", "run_tree", "worker_id"]

log = logging.getLogger(__name__)

MARKER, STARTED = "tree.json", "started.json"
#: The columns of a tree's distinct fruits in its marker and in ``OUT/fruits.csv``.
FRUIT_FIELDS = (
    "fruit",
    "frame",
    "views",
    "diameter_mm",
    "diameter_std_mm",
    "size_class",
    "center_x_m",
    "center_y_m",
    "center_z_m",
    "frame_of_reference",
    "method",
    "score",
)


@dataclass(frozen=True)
class OrchardSettings:
    """The batch's settings, the same for every tree (a tree's own are its manifest row's).

    Attributes:
        rgbd: the RGB-D road's options.
        video: the video road's options (a row's ``marker_size_mm`` sets its marker side).
        seed: seed of the random parts; every tree uses it (frame ``i``: ``seed + i``).
        every: of an RGB-D recording (``.mkv``/``.bag``), every N-th frame.
        track: join each fruit's views across a sequence's frames (RGB-D road; True, or the
            tracker's options, e.g. :func:`pomona.rgbd.track.track_profile` of the sizing
            profile); False: every frame's fruits counted on their own.
    """

    rgbd: RGBDConfig = field(default_factory=RGBDConfig)
    video: VideoConfig = field(default_factory=VideoConfig)
    seed: int = 0
    every: int = 1
    track: bool | TrackOptions = True

    def __post_init__(self) -> None:
        if self.every < 1:
            raise InputError(f"every must be >= 1, got {self.every}")

    def for_road(self, road: str) -> dict:
        """The settings that decide a ``road`` tree's results, JSON-able (part of its key)."""
        from pomona.io.results import to_jsonable

        if road == "video":
            return {"video": to_jsonable(dataclasses.asdict(self.video))}
        rgbd = to_jsonable(dataclasses.asdict(self.rgbd))
        track = self.track
        if not isinstance(track, bool):
            track = to_jsonable(dataclasses.asdict(track))
        return {"rgbd": rgbd, "seed": self.seed, "every": self.every, "track": track}


@dataclass(frozen=True)
class TreeOutcome:
    """What became of one tree.

    Attributes:
        key: its output folder's name (:attr:`TreeSpec.key`).
        status: ``"done"`` (run now), ``"reused"`` (complete from an earlier run with the same
            inputs and settings) or ``"failed"``.
        error: why it failed, else None.
        fruits: its distinct fruits, one dict of :data:`FRUIT_FIELDS` each (mm and m as named).
        frames: frames with results.
        seconds: wall time of the run that made its results, seconds.
        task_seconds: wall time of this task (for a reused tree: the check alone).
        worker: ``host:pid`` of the process that ran this task.
        read_bytes, write_bytes: bytes this task's process read and wrote meanwhile (the
            operating system's count of read and write calls: files, and a little socket
            traffic); None where the platform does not count them.
    """

    key: str
    status: str
    error: str | None = None
    fruits: tuple[dict, ...] = ()
    frames: int = 0
    seconds: float = 0.0
    task_seconds: float = 0.0
    worker: str = ""
    read_bytes: int | None = None
    write_bytes: int | None = None


def worker_id() -> str:
    """``host:pid`` of this process."""
    return f"{socket.gethostname()}:{os.getpid()}"


def _io_chars() -> tuple[int, int] | None:
    try:
        import psutil

        c = psutil.Process().io_counters()
        return int(c.read_chars), int(c.write_chars)
    except (ImportError, AttributeError, OSError):
        return None


def run_tree(
    spec: TreeSpec, out_root: str | Path, settings: OrchardSettings, redo: bool = False
) -> TreeOutcome:
    """Run one tree into ``out_root/trees/KEY/`` unless it is complete with its present inputs
    and settings (module docstring); ``redo``: run it again all the same.

    Raises:
        OSError: its files could not be read or written (Dask retries the task).
    """
    t0, io0 = time.perf_counter(), _io_chars()
    out = Path(out_root) / "trees" / spec.key
    try:
        digests = input_digests(spec)
        key = tree_key(spec, settings.for_road(spec.road), digests)
        payload = None if redo else load_stage(out / MARKER, key)
        status = "reused"
        if payload is None:
            status, payload = "done", _run(spec, out, settings, key, redo, digests)
        error = None
    except PomonaError as exc:
        status, payload, error = "failed", {}, str(exc)
    except OSError:
        raise
    except Exception as exc:  # a bug on one tree must not lose the orchard
        log.debug("tree %s failed", spec.key, exc_info=True)
        status, payload = "failed", {}
        error = f"unexpected {type(exc).__name__}: {exc} (a bug; please report it)"
    io1 = _io_chars()
    return TreeOutcome(
        key=spec.key,
        status=status,
        error=error,
        fruits=tuple(payload.get("fruits", ())),
        frames=int(payload.get("frames", 0)),
        seconds=float(payload.get("seconds", 0.0)),
        task_seconds=time.perf_counter() - t0,
        worker=worker_id(),
        read_bytes=None if io0 is None or io1 is None else io1[0] - io0[0],
        write_bytes=None if io0 is None or io1 is None else io1[1] - io0[1],
    )


def _run(
    spec: TreeSpec, out: Path, settings: OrchardSettings, key: dict, redo: bool, digests: dict
) -> dict:
    """Run the tree's road and write its marker last; returns the marker's payload.
    ``digests``: its input files' (:func:`~pomona.orchard.fingerprint.input_digests`)."""
    import cv2

    cv2.setNumThreads(1)
    t0 = time.perf_counter()
    out.mkdir(parents=True, exist_ok=True)
    (out / MARKER).unlink(missing_ok=True)
    resume = load_stage(out / STARTED, key) is not None
    store_stage(out / STARTED, key, {"worker": worker_id()})
    if spec.road == "video":
        fruits, frames = _video_tree(spec, out, settings)
    else:
        fruits, frames = _rgbd_tree(spec, out, settings, redo or not resume, digests)
    payload = {
        "tree": spec.tree,
        "date": spec.date,
        "fruits": fruits,
        "frames": frames,
        "seconds": time.perf_counter() - t0,
        "worker": worker_id(),
    }
    store_stage(out / MARKER, key, payload)
    return payload


def _fruit_row(row: dict) -> dict:
    """A ``fruits.json`` row cut to :data:`FRUIT_FIELDS`."""
    track = row.get("track")
    c = row.get("center_m") or [None] * 3
    return {
        "fruit": row.get("id") if track is None else track,
        "frame": row.get("frame"),
        "views": row.get("views", 1),
        "diameter_mm": row.get("diameter_mm"),
        "diameter_std_mm": row.get("diameter_std_mm"),
        "size_class": row.get("size_class"),
        "center_x_m": c[0],
        "center_y_m": c[1],
        "center_z_m": c[2],
        "frame_of_reference": row.get("frame_of_reference", "camera"),
        "method": row.get("method"),
        "score": row.get("score"),
    }


def _rgbd_frames(spec: TreeSpec, out: Path, every: int) -> list:
    """The tree's frames: a sequence folder's, or a recording's extracted into
    ``out/recording/`` (resumable)."""
    from pomona.io.sources import open_rgbd_source

    frames, _ = open_rgbd_source(
        spec.path, out, intrinsics=spec.intrinsics, depth_scale=spec.depth_scale, every=every
    )
    return frames


def _rgbd_tree(spec: TreeSpec, out: Path, settings: OrchardSettings, redo: bool, digests: dict):
    """``(distinct fruit rows, frames with results)`` of the RGB-D road on the tree (its frames'
    fingerprints taking the tree's input ``digests``, not reading those files again)."""
    from pomona.io.records import records_to_json
    from pomona.pipelines.sequence import run_sequence

    frames = _rgbd_frames(spec, out, settings.every)
    summary = run_sequence(
        frames,
        out,
        config=settings.rgbd,
        redo=redo,
        rng_seed=settings.seed,
        jobs=1,
        title=f"pomona: tree {spec.key}",
        track=settings.track,
        digests=digests,
    )
    n_ok = len(summary.done) + len(summary.reused)
    if n_ok == 0:
        name, err = summary.failed[0] if summary.failed else ("-", "no frames")
        raise InputError(f"none of its {len(frames)} frame(s) could be processed ({name}: {err})")
    recs = list(summary.records)
    if summary.n_tracks is not None:
        recs = one_per_fruit(recs)
    return [_fruit_row(r) for r in records_to_json(recs)], n_ok


def _video_tree(spec: TreeSpec, out: Path, settings: OrchardSettings):
    """``(fruit rows, keyframes registered)`` of the video road on the tree.

    Raises:
        InputError: no metric scale (no marker side given, or the markers not found): its
            sizes would be model units, which an orchard's millimetres cannot take.
    """
    from pomona.io.records import records_to_json
    from pomona.io.video_outputs import write_video_outputs
    from pomona.pipelines.video import run_video

    cfg = settings.video
    if spec.marker_size_m is not None:
        cfg = dataclasses.replace(
            cfg, scale=dataclasses.replace(cfg.scale, marker_side_m=spec.marker_size_m)
        )
    result = run_video(spec.path, out, cfg, spec.intrinsics)
    options = {"source": str(spec.path), "intrinsics": spec.intrinsics}
    options["config"] = dataclasses.asdict(cfg)
    write_video_outputs(
        out, result, options=options, frame_names=spec.path.is_file(), title=f"pomona: {spec.key}"
    )
    if result.scale.world_from_model is None:
        raise InputError(
            f"no metric scale ({result.scale.warning or 'no marker side given'}): give the "
            "row's marker_size_mm and film the markers"
        )
    return [_fruit_row(r) for r in records_to_json(result.records)], (
        result.reconstruction.n_registered
    )
