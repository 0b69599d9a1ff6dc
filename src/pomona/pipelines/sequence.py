"""Run the RGB-D road over a sequence: per-frame results on disk, resumable, then one summary.

Layout of the output folder ``OUT``::

    OUT/frames/NAME.json     the fruits of one frame (written atomically as each frame finishes),
                             its timings and its depth noise as measured (``depth_noise_mm``)
    OUT/overlays/NAME.png    the frame with each fruit's outline, id and diameter (drawn when the
                             run ends, from the final records)
    OUT/clouds/NAME.ply      the fruits' points (coloured by fruit) and their fitted spheres
    OUT/fruits.json          every fruit of every frame, the pomona version, the resolved options,
                             ``frames``: the frames with results, ``inputs``: each frame's
                             input fingerprints (:func:`frame_inputs`), by name,
                             ``tracking``: how the frames were registered and how many distinct
                             fruits they show (below),
                             ``failed_frames``: the frames skipped, ``{"frame", "error"}`` each,
                             ``instances_without_depth``: fruit-coloured regions with no depth
                             to locate them (outside the depth camera's view, depth holes), and
                             ``depth_noise_mm``: each frame's measured depth noise, by name,
                             ``warnings``: each frame's plausibility warnings, by name
                             (:mod:`pomona.rgbd.plausibility`)
    OUT/fruits.csv           one row per fruit
    OUT/report.html          counts, sizes, EU size bands, overlays and a table

A fruit seen in several frames is one track (:mod:`pomona.pipelines.tracking`, with
:mod:`pomona.rgbd.track`: the frames registered by their fruits' centres): its records in
``fruits.json`` carry the track's fused diameter and centre (``diameter_mm``, ``center_m``,
their ``_std_mm``), ``track`` (its number, from 1) and ``views`` (frames fused), and keep the
frame's own measurement as ``view_diameter_mm``, ``view_diameter_std_mm`` and
``view_center_m``. ``frames/NAME.json`` and the clouds hold the
frame's own measurements; the overlays show the fused ones.

A rerun skips frames whose ``frames/NAME.json`` was made from the same inputs with the same
options (its key, :mod:`pomona.io.frame_results`: the content fingerprints of the frame's colour
and depth images and of the model weights, its intrinsics and depth scale, every option of the
road, pomona's version), unless told to redo them, so an interrupted run picks up where it
stopped and a changed frame is processed again, alone. A run where every frame fails raises
:class:`InputError` and writes nothing: an earlier run's results stay as they were. Otherwise the
files of the frames without a result in this run (no longer in the sequence, or failed) are
removed, so the report and the folders show this run's frames only.

:func:`run_sequence` composes three steps: process (each frame through
:func:`pomona.pipelines.rgbd.process_frame`, its results file and cloud written as it finishes),
track (:func:`pomona.pipelines.tracking.track_records`), write (each frame's fruits found again
and its overlay, then ``fruits.json``, ``fruits.csv`` and the report).
"""

from __future__ import annotations

import dataclasses
import hashlib
import logging
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path

from pomona.errors import InputError, PomonaError
from pomona.io.atomic import remove_stale_temps
from pomona.io.frame_results import (
    FrameRecords,
    frame_results_path,
    read_frame_results,
    write_frame_results,
)
from pomona.io.fruit_clouds import write_fruits_ply
from pomona.io.records import records_to_json
from pomona.io.results import to_jsonable, write_results
from pomona.io.rgbd import RGBDFrame, RGBDFrameRef
from pomona.io.stage_cache import file_digest
from pomona.pipelines.rgbd import RGBDConfig, fruit_records, process_frame
from pomona.pipelines.tracking import TrackedRecords, track_records
from pomona.pipelines.workers import run_tasks
from pomona.records import FruitRecord
from pomona.report.overlay import write_overlay
from pomona.report.run import write_run_report
from pomona.rgbd.track import TrackOptions
from pomona.segment2d import make_segmenter

__all__ = [
    "ProgressFn",
    "SequenceSummary",
    "TrackedRecords",
    "config_dict",
    "run_sequence",
    "track_records",
]

log = logging.getLogger(__name__)

ProgressFn = Callable[[int, int, str], None]


@dataclass(frozen=True)
class SequenceSummary:
    """What a run did: fruit records, frames done, skipped (already done) and failed, and how
    many 2D instances had no depth to locate them (see
    :class:`pomona.pipelines.rgbd.FrameResult`), and each frame's plausibility warnings as
    (frame, :meth:`pomona.rgbd.plausibility.PlausibilityWarning.to_dict`)."""

    records: tuple[FruitRecord, ...]
    done: tuple[str, ...]
    reused: tuple[str, ...]
    failed: tuple[tuple[str, str], ...]
    timings: dict
    no_depth: int = 0
    n_tracks: int | None = None
    warnings: tuple[tuple[str, dict], ...] = ()


def config_dict(config: RGBDConfig) -> dict:
    """The resolved options as a JSON-able dict."""
    return to_jsonable(dataclasses.asdict(config))


# --- process ----------------------------------------------------------------------------------


def _digest(path: Path | None, known: Mapping[Path, str] | None = None) -> str | None:
    """SHA-256 of a file (None: no file, or unreadable: the frame fails on reading it); one in
    ``known`` (by path) is not read again."""
    if path is None:
        return None
    if known and path in known:
        return known[path]
    try:
        return file_digest(path)
    except OSError:
        return None


def _array_digest(a) -> str:
    """SHA-256 of an array's shape, type and bytes."""
    import numpy as np

    a = np.ascontiguousarray(a)
    h = hashlib.sha256(f"{a.shape}{a.dtype.str}".encode())
    h.update(a.view(np.uint8).reshape(-1).data)
    return h.hexdigest()


def weights_digest(cfg: RGBDConfig) -> str | None:
    """SHA-256 of the models a frame's result hangs on: the segmenter's weights and the learned
    3D stage's (``cfg.pointnet``); None where there is neither."""
    parts = []
    for w in (cfg.segmenter_options.get("weights"), cfg.pointnet):
        if w is not None:
            parts.append(_digest(Path(w)) if Path(w).is_file() else str(w))
    return "+".join(parts) if parts else None


def frame_inputs(
    item: RGBDFrameRef | RGBDFrame,
    weights: str | None = None,
    digests: Mapping[Path, str] | None = None,
) -> dict:
    """The fingerprints of what one frame's result is made from: its colour and depth images'
    content (``color``, ``depth``: SHA-256 of the files; of a frame in memory, None, and
    ``color_pixels``, ``depth_pixels``: SHA-256 of its arrays), its intrinsics, its depth scale
    (units per metre; None in memory) and the model ``weights``' digest. ``digests``: files'
    SHA-256 already made (:func:`pomona.io.stage_cache.file_digest`), by path, taken as they
    are."""
    if isinstance(item, RGBDFrameRef):
        c, d = _digest(item.color_path, digests), _digest(item.depth_path, digests)
        files = {"color": c, "depth": d}
        scale = item.depth_scale
    else:
        files = {
            "color": None,
            "depth": None,
            "color_pixels": _array_digest(item.color),
            "depth_pixels": _array_digest(item.depth_m),
        }
        scale = None
    return {
        **files,
        "intrinsics": to_jsonable(item.intrinsics),
        "depth_scale": scale,
        "weights": weights,
    }


@dataclass(frozen=True)
class _Outcome:
    """What became of one frame: its records and what else its results file keeps (None if it
    failed, with ``error``), and whether an earlier run's file gave them."""

    name: str
    frame: FrameRecords | None
    error: str | None = None
    reused: bool = False


def _run_frame(
    item: RGBDFrameRef | RGBDFrame,
    seed: int,
    out: Path,
    cfg: RGBDConfig,
    options: dict,
    inputs: dict | None = None,
) -> _Outcome:
    """Process one frame and write its results file and cloud; a failure is an outcome, not an
    exception.

    The frame's random parts (its segmenter's and the road's) are seeded by ``seed`` alone, so
    its result does not depend on which frames ran before it or where."""
    name = item.name
    try:
        frame = item.load() if isinstance(item, RGBDFrameRef) else item
        segmenter = make_segmenter(cfg.segmenter, seed=seed, **cfg.segmenter_options)
        result = process_frame(
            frame.color,
            frame.depth_m,
            frame.intrinsics,
            config=cfg,
            segmenter=segmenter,
            name=name,
            rng=seed,
        )
    except PomonaError as exc:
        return _Outcome(name, None, str(exc))
    except Exception as exc:  # a bug on one frame must not lose the others' results
        log.debug("frame %s failed", name, exc_info=True)
        return _Outcome(
            name, None, f"unexpected {type(exc).__name__}: {exc} (a bug; please report it)"
        )
    cloud = out / "clouds" / f"{name}.ply"
    if result.fruits:
        write_fruits_ply(
            cloud,
            [f.points for f in result.fruits],
            [(f.estimate.center, f.estimate.radius) for f in result.fruits],
        )
    else:
        cloud.unlink(missing_ok=True)  # an earlier run's, of other fruits
    kept = FrameRecords(
        name,
        tuple(fruit_records(result)),
        result.n_instances,
        result.n_no_depth,
        result.depth_noise,
        dict(result.timings),
        warnings=tuple(w.to_dict() for w in result.warnings),
    )
    write_frame_results(frame_results_path(out, name), kept, options, inputs)
    return _Outcome(name, kept)


def _worker_init() -> None:
    """A worker process runs OpenCV on its own thread only (the workers are the parallelism)."""
    import cv2

    cv2.setNumThreads(1)


def _run_parallel(
    todo, inputs: dict, jobs: int, rng_seed: int, out: Path, cfg: RGBDConfig, options: dict
):
    """``(index, outcome)`` of each ``(index, item)`` of ``todo`` as the frames finish, from
    ``jobs`` worker processes (:func:`pomona.pipelines.workers.run_tasks`: a dead worker's
    frames are processed again, and the run fails if workers keep dying)."""
    names = {i: item.name for i, item in todo}

    def failed(i: int, exc: Exception) -> _Outcome:
        return _Outcome(names[i], None, f"worker process failed: {type(exc).__name__}: {exc}")

    tasks = {i: (item, rng_seed + i, out, cfg, options, inputs[i]) for i, item in todo}
    yield from run_tasks(
        _run_frame, tasks, jobs, init=_worker_init, failed=failed, what="frame", label=names.get
    )


def _process_frames(
    frames: list[RGBDFrameRef | RGBDFrame],
    out: Path,
    cfg: RGBDConfig,
    *,
    redo: bool = False,
    jobs: int = 1,
    rng_seed: int = 0,
    progress: ProgressFn | None = None,
    total: int | None = None,
    inputs: dict[int, dict],
    digests: Mapping[Path, str] | None = None,
) -> dict[int, _Outcome]:
    """The outcome of each frame (by index): its results file of an earlier run from the same
    inputs with the same options (unless ``redo``), else the frame processed (``jobs`` at once),
    its results file and cloud written. ``progress(done, total, name)`` after each (in the
    order they finish). ``inputs``: each frame's :func:`frame_inputs`, filled in."""
    options = config_dict(cfg)
    total = total or len(frames)
    outcomes: dict[int, _Outcome] = {}
    weights = weights_digest(cfg)
    todo = []
    for i, item in enumerate(frames):
        inputs[i] = frame_inputs(item, weights, digests)
        path = frame_results_path(out, item.name)
        prev = (
            None
            if redo
            else read_frame_results(path, item.name, options, inputs[i], need_masks=True)
        )
        if prev is None:
            todo.append((i, item))
            continue
        outcomes[i] = _Outcome(item.name, prev, reused=True)
        if progress:
            progress(len(outcomes), total, item.name)
    if jobs > 1 and len(todo) > 1:
        results = _run_parallel(todo, inputs, min(jobs, len(todo)), rng_seed, out, cfg, options)
    else:
        results = (
            (i, _run_frame(item, rng_seed + i, out, cfg, options, inputs[i])) for i, item in todo
        )
    for i, outcome in results:
        outcomes[i] = outcome
        if outcome.error is not None:
            log.warning("frame %s skipped: %s", outcome.name, outcome.error)
        if progress:
            progress(len(outcomes), total, outcome.name)
    return outcomes


@dataclass
class _Processed:
    """The frames processed, in the order given: each one that has records (its index in the
    given frames and its :class:`FrameRecords`), those done, reused and failed (with the
    error), and the stage timings summed over those done."""

    index: list[int] = field(default_factory=list)
    frames: list[FrameRecords] = field(default_factory=list)
    done: list[str] = field(default_factory=list)
    reused: list[str] = field(default_factory=list)
    failed: list[tuple[str, str]] = field(default_factory=list)
    times: dict[str, float] = field(default_factory=dict)

    @classmethod
    def of(cls, outcomes: dict[int, _Outcome]) -> _Processed:
        run = cls()
        for i in sorted(outcomes):
            o = outcomes[i]
            if o.frame is None:
                run.failed.append((o.name, o.error))
                continue
            (run.reused if o.reused else run.done).append(o.name)
            run.index.append(i)
            run.frames.append(o.frame)
            for k, v in ({} if o.reused else o.frame.timings).items():
                run.times[k] = run.times.get(k, 0.0) + v
        return run

    @property
    def no_depth(self) -> int:
        """2D instances without depth to locate them, over the frames with records."""
        return sum(f.n_no_depth for f in self.frames)


# --- track ------------------------------------------------------------------------------------


def _track(run: _Processed, track: bool | TrackOptions) -> TrackedRecords | None:
    """The frames' records joined into tracks (None: ``track`` False)."""
    if track is False:
        return None
    opts = track if isinstance(track, TrackOptions) else TrackOptions()
    return track_records([(f.name, list(f.records)) for f in run.frames], opts)


# --- write ------------------------------------------------------------------------------------


def _final_records(
    item: RGBDFrameRef | RGBDFrame,
    k: int,
    frame: FrameRecords,
    tracked: TrackedRecords | None,
    out: Path,
) -> list[FruitRecord]:
    """Frame ``k``'s final records (its tracked ones and, after them, the fruits its tracks
    find again in its depth), its overlay drawn with them: the frame is read again for both."""
    recs = list(frame.records) if tracked is None else tracked.records[k]
    try:
        img = item.load() if isinstance(item, RGBDFrameRef) else item
    except PomonaError as exc:  # it was read before: changed or removed since
        log.warning("frame %s: not read again for its overlay: %s", frame.name, exc)
        return recs
    if tracked is not None:
        recs = tracked.refind(k, img.depth_m, img.intrinsics, frame.depth_noise)
    write_overlay(out / "overlays" / f"{frame.name}.png", img.color, recs)
    return recs


def _finish_frames(
    items: list, run: _Processed, tracked: TrackedRecords | None, out: Path, jobs: int
) -> list[FruitRecord]:
    """Every frame's final records (:func:`_final_records`), in order. With ``jobs`` > 1 in
    threads: the reading and the PNG encoding release the GIL."""
    n = len(run.frames)

    def one(k: int) -> list[FruitRecord]:
        return _final_records(items[run.index[k]], k, run.frames[k], tracked, out)

    if jobs > 1 and n > 1:
        from concurrent.futures import ThreadPoolExecutor

        with ThreadPoolExecutor(jobs) as pool:
            final = list(pool.map(one, range(n)))
    else:
        final = [one(k) for k in range(n)]
    return [r for recs in final for r in recs]


def _write_results(
    out: Path,
    records: list[FruitRecord],
    options: dict,
    run: _Processed,
    tracked: TrackedRecords | None,
    title: str,
    inputs: dict[str, dict],
) -> None:
    """``fruits.json`` (with the frames processed, the failed ones, every frame's inputs
    (:func:`frame_inputs`), the instances without depth, each frame's depth noise and the
    tracking), ``fruits.csv`` and ``report.html``."""
    extra = {
        "frames": [f.name for f in run.frames],
        "failed_frames": [{"frame": n, "error": e} for n, e in run.failed],
        "inputs": inputs,
        "instances_without_depth": run.no_depth,
        "depth_noise_mm": {
            f.name: 1000.0 * f.depth_noise for f in run.frames if f.depth_noise is not None
        },
        "warnings": {f.name: list(f.warnings) for f in run.frames if f.warnings},
    }
    if tracked is not None:
        extra["tracking"] = tracked.info
    write_results(out, records_to_json(records), options=options, extra=extra)
    write_run_report(out, n_frames=len(run.done) + len(run.reused), title=title)


# Each frame's files in the output folder: (sub-folder, suffix).
_FRAME_FILES = (("frames", ".json"), ("clouds", ".ply"), ("overlays", ".png"))


def remove_leftovers(out: Path, keep: set[str]) -> list[Path]:
    """Remove the pictures and clouds (``overlays/NAME.png``, ``clouds/NAME.ply``) of every frame
    not in ``keep``: an earlier run's frames no longer in the sequence, left out of this run
    (``--max-frames``, ``--every``) or failed in it must not appear in this run's report. Their
    ``frames/NAME.json`` stay: a cache keyed by the frame's input fingerprints, never read for
    another frame's inputs, so a later run over them reuses what is still valid instead of
    computing it again. Returns the paths removed."""
    gone = []
    for folder, suffix in _FRAME_FILES:
        if folder == "frames":
            continue
        for p in sorted((out / folder).glob(f"*{suffix}")):
            if p.stem not in keep and p.is_file():
                p.unlink()
                gone.append(p)
    if gone:
        log.info("removed %d file(s) of frames not in this run: %s", len(gone), gone[:3])
    return gone


def _output_folder(out_dir: str | Path, jobs) -> tuple[Path, int]:
    """The output folder (its ``frames/`` made) and ``jobs`` as a whole number.

    Raises:
        InputError: ``jobs`` not a positive whole number, or ``out_dir`` a file.
    """
    if int(jobs) != jobs or jobs < 1:
        raise InputError(f"jobs must be a positive whole number, got {jobs!r}")
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise InputError(f"output {out} exists and is not a folder")
    (out / "frames").mkdir(parents=True, exist_ok=True)
    for folder in (out, *(out / f for f, _ in _FRAME_FILES)):
        remove_stale_temps(folder)  # of a run killed while writing
    return out, int(jobs)


def run_sequence(
    frames: Iterable[RGBDFrameRef | RGBDFrame],
    out_dir: str | Path,
    *,
    config: RGBDConfig | None = None,
    redo: bool = False,
    progress: ProgressFn | None = None,
    n_frames: int | None = None,
    rng_seed: int = 0,
    jobs: int = 1,
    title: str = "pomona: fruits found",
    track: bool | TrackOptions = True,
    digests: Mapping[Path, str] | None = None,
) -> SequenceSummary:
    """Run the RGB-D road on every frame and write the output folder (module docstring).

    Args:
        frames: frames to read lazily (:class:`RGBDFrameRef`) or frames in memory.
        out_dir: the output folder.
        config: options of the road.
        redo: process frames again even when a result with the same options exists.
        progress: called as ``progress(done, total, frame_name)`` after each frame (in the order
            they finish).
        n_frames: the total for ``progress`` when ``frames`` has no length.
        rng_seed: seed of the random parts (K-means samples, RANSAC); frame ``i`` uses
            ``rng_seed + i`` (and a segmenter of its own), so a resumed or parallel run gives the
            same results as an uninterrupted serial one.
        jobs: frames processed at once, each in a worker process of its own (1: in this
            process, one after the other).
        track: join a fruit's records across frames and fuse them (True, or the options of
            :mod:`pomona.rgbd.track`); False: every frame's fruits as measured there alone.
        digests: the frames' files' SHA-256 already made (by path, as
            :func:`pomona.orchard.fingerprint.input_digests`): their fingerprints take these
            rather than read the files again.
    """
    cfg = config or RGBDConfig()
    out, jobs = _output_folder(out_dir, jobs)
    make_segmenter(cfg.segmenter, **cfg.segmenter_options)  # bad options fail here, not per frame
    items = list(frames)
    inputs: dict[int, dict] = {}
    outcomes = _process_frames(
        items,
        out,
        cfg,
        redo=redo,
        jobs=jobs,
        rng_seed=rng_seed,
        progress=progress,
        total=n_frames or len(items),
        inputs=inputs,
        digests=digests,
    )
    run = _Processed.of(outcomes)
    if not run.frames:
        name, err = run.failed[0] if run.failed else ("-", "no frames given")
        raise InputError(
            f"none of the {len(items)} frame(s) could be processed (first, {name}: {err}); "
            f"the results of earlier runs in {out} are left as they were"
        )
    remove_leftovers(out, {f.name for f in run.frames})
    tracked = _track(run, track)
    records = _finish_frames(items, run, tracked, out, jobs)
    _write_results(
        out,
        records,
        config_dict(cfg),
        run,
        tracked,
        title,
        {items[i].name: v for i, v in inputs.items()},
    )
    return SequenceSummary(
        tuple(records),
        tuple(run.done),
        tuple(run.reused),
        tuple(run.failed),
        run.times,
        run.no_depth,
        None if tracked is None else tracked.info["distinct_fruits"],
        tuple((f.name, w) for f in run.frames for w in f.warnings),
    )
