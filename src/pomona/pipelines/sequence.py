"""Run the RGB-D road over a sequence: per-frame results on disk, resumable, then one summary.

Layout of the output folder ``OUT``::

    OUT/frames/NAME.json     the fruits of one frame (written atomically as each frame finishes),
                             its timings and its depth noise as measured (``depth_noise_mm``)
    OUT/overlays/NAME.png    the frame with each fruit's outline, id and diameter
    OUT/clouds/NAME.ply      the fruits' points (coloured by fruit) and their fitted spheres
    OUT/fruits.json          every fruit of every frame, the pomona version, the resolved options,
                             ``failed_frames``: the frames skipped, ``{"frame", "error"}`` each,
                             ``instances_without_depth``: fruit-coloured regions with no depth
                             to locate them (outside the depth camera's view, depth holes), and
                             ``depth_noise_mm``: each frame's measured depth noise, by name
    OUT/fruits.csv           one row per fruit
    OUT/report.html          counts, sizes, EU size bands, overlays and a table

A rerun skips frames whose ``frames/NAME.json`` was made with the same options, unless told to
redo them, so an interrupted run picks up where it stopped.
"""

from __future__ import annotations

import dataclasses
import json
import logging
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pomona.errors import InputError, PomonaError
from pomona.io.atomic import write_json_atomic
from pomona.io.pointcloud import label_colors, merge_meshes, sphere_mesh, write_ply
from pomona.io.results import to_jsonable, write_results
from pomona.io.rgbd import RGBDFrame, RGBDFrameRef
from pomona.pipelines.rgbd import FrameResult, RGBDConfig, fruit_records, process_frame
from pomona.report.overlay import draw_fruits, save_rgb_png
from pomona.report.run import write_run_report
from pomona.segment2d import make_segmenter

log = logging.getLogger(__name__)

ProgressFn = Callable[[int, int, str], None]


@dataclass(frozen=True)
class SequenceSummary:
    """What a run did: fruit records, frames done, skipped (already done) and failed, and how
    many 2D instances had no depth to locate them (see :class:`FrameResult`)."""

    records: tuple[dict, ...]
    done: tuple[str, ...]
    reused: tuple[str, ...]
    failed: tuple[tuple[str, str], ...]
    timings: dict
    no_depth: int = 0


def config_dict(config: RGBDConfig) -> dict:
    """The resolved options as a JSON-able dict."""
    return to_jsonable(dataclasses.asdict(config))


def _label(record: dict) -> str:
    """Overlay text of one fruit: id, diameter and its uncertainty, e.g. ``"3: 74+-2 mm"``."""
    std = record.get("diameter_std_mm")
    # OpenCV's Hershey fonts are ASCII only.
    pm = f"+-{std:.0f}" if isinstance(std, (int, float)) and np.isfinite(std) else ""
    return f"{record['id']}: {record['diameter_mm']:.0f}{pm} mm"


def _write_frame_outputs(out: Path, frame: RGBDFrame, result: FrameResult, records: list[dict]):
    labels = [_label(r) for r in records]
    img = draw_fruits(frame.color, [f.mask for f in result.fruits], labels)
    save_rgb_png(out / "overlays" / f"{frame.name}.png", img)
    if result.fruits:
        pts = np.concatenate([f.points for f in result.fruits])
        lab = np.concatenate([np.full(len(f.points), k) for k, f in enumerate(result.fruits)])
        meshes = [sphere_mesh(f.estimate.center, f.estimate.radius, 12) for f in result.fruits]
        mv, mt = merge_meshes(meshes)
        mlab = np.concatenate([np.full(len(m[0]), k) for k, m in enumerate(meshes)])
        colors = np.concatenate([label_colors(lab), (label_colors(mlab) // 2 + 127)])
        write_ply(
            out / "clouds" / f"{frame.name}.ply",
            np.concatenate([pts, mv]),
            colors=colors.astype(np.uint8),
            faces=mt + len(pts),
        )


@dataclass(frozen=True)
class _Outcome:
    """What became of one frame: its fruit records (None if it failed, with ``error``), the
    stage timings (seconds), its instances without depth and its measured depth noise."""

    name: str
    records: list[dict] | None
    error: str | None = None
    timings: dict = dataclasses.field(default_factory=dict)
    no_depth: int = 0
    reused: bool = False
    depth_noise_mm: float | None = None


def _previous(path: Path, name: str, options: dict) -> _Outcome | None:
    """The result of an earlier run of this frame with the same options, if there is one."""
    if not path.exists():
        return None
    try:
        prev = json.loads(path.read_text())
        if prev.get("options") != options:
            log.info("frame %s: earlier result made with other options, processing", name)
            return None
        if not isinstance(prev["fruits"], list):
            raise TypeError("'fruits' is not a list")
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        log.warning("frame %s: unreadable previous result, processing again", name)
        return None
    log.info("frame %s: done in an earlier run, skipped", name)
    no_depth = int(prev.get("instances_without_depth", 0))
    noise = prev.get("depth_noise_mm")
    noise = float(noise) if isinstance(noise, (int, float)) else None
    return _Outcome(name, prev["fruits"], no_depth=no_depth, reused=True, depth_noise_mm=noise)


def _run_frame(
    item: RGBDFrameRef | RGBDFrame, seed: int, out: Path, cfg: RGBDConfig, options: dict
) -> _Outcome:
    """Process one frame and write its outputs; a failure is an outcome, not an exception.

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
    recs = fruit_records(result)
    noise_mm = None if result.depth_noise is None else 1000.0 * result.depth_noise
    _write_frame_outputs(out, frame, result, recs)
    write_json_atomic(
        out / "frames" / f"{name}.json",
        to_jsonable(
            {
                "frame": name,
                "options": options,
                "fruits": recs,
                "instances": result.n_instances,
                "instances_without_depth": result.n_no_depth,
                "depth_noise_mm": noise_mm,
                "timings": result.timings,
            }
        ),
    )
    return _Outcome(
        name,
        recs,
        timings=dict(result.timings),
        no_depth=result.n_no_depth,
        depth_noise_mm=noise_mm,
    )


def _worker_init() -> None:
    """A worker process runs OpenCV on its own thread only (the workers are the parallelism)."""
    import cv2

    cv2.setNumThreads(1)


def _run_parallel(todo, jobs: int, rng_seed: int, out: Path, cfg: RGBDConfig, options: dict):
    """``(index, outcome)`` of each ``(index, item)`` of ``todo`` as the frames finish, from
    ``jobs`` worker processes."""
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor, as_completed

    # "spawn": fresh interpreters, safe beside OpenCV's and numba's threads in this process.
    ctx = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(jobs, mp_context=ctx, initializer=_worker_init) as pool:
        futures = {
            pool.submit(_run_frame, item, rng_seed + i, out, cfg, options): (i, item.name)
            for i, item in todo
        }
        for fut in as_completed(futures):
            i, name = futures[fut]
            try:
                yield i, fut.result()
            except Exception as exc:  # the worker itself died (killed, out of memory)
                yield i, _Outcome(name, None, f"worker process failed: {type(exc).__name__}: {exc}")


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
    """
    cfg = config or RGBDConfig()
    if int(jobs) != jobs or jobs < 1:
        raise InputError(f"jobs must be a positive whole number, got {jobs!r}")
    jobs = int(jobs)
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise InputError(f"output {out} exists and is not a folder")
    (out / "frames").mkdir(parents=True, exist_ok=True)
    options = config_dict(cfg)
    make_segmenter(cfg.segmenter, **cfg.segmenter_options)  # bad options fail here, not per frame
    frames = list(frames)
    total = n_frames or len(frames)
    outcomes: dict[int, _Outcome] = {}
    todo = []
    finished = 0
    for i, item in enumerate(frames):
        prev = None if redo else _previous(out / "frames" / f"{item.name}.json", item.name, options)
        if prev is None:
            todo.append((i, item))
            continue
        outcomes[i] = prev
        finished += 1
        if progress:
            progress(finished, total, item.name)
    if jobs > 1 and len(todo) > 1:
        results = _run_parallel(todo, min(jobs, len(todo)), rng_seed, out, cfg, options)
    else:
        results = ((i, _run_frame(item, rng_seed + i, out, cfg, options)) for i, item in todo)
    for i, outcome in results:
        outcomes[i] = outcome
        if outcome.error is not None:
            log.warning("frame %s skipped: %s", outcome.name, outcome.error)
        finished += 1
        if progress:
            progress(finished, total, outcome.name)

    records: list[dict] = []
    done, reused, failed = [], [], []
    no_depth = 0
    noise: dict[str, float] = {}
    times: dict[str, float] = {}
    for i in sorted(outcomes):
        o = outcomes[i]
        if o.records is None:
            failed.append((o.name, o.error))
            continue
        (reused if o.reused else done).append(o.name)
        records += o.records
        no_depth += o.no_depth
        if o.depth_noise_mm is not None:
            noise[o.name] = o.depth_noise_mm
        for k, v in o.timings.items():
            times[k] = times.get(k, 0.0) + v
    failed_doc = [{"frame": n, "error": e} for n, e in failed]
    extra = {
        "failed_frames": failed_doc,
        "instances_without_depth": no_depth,
        "depth_noise_mm": noise,
    }
    write_results(out, records, options=options, extra=extra)
    write_run_report(out, n_frames=len(done) + len(reused), title=title)
    return SequenceSummary(
        tuple(records), tuple(done), tuple(reused), tuple(failed), times, no_depth
    )
