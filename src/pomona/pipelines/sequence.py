"""Run the RGB-D road over a sequence: per-frame results on disk, resumable, then one summary.

Layout of the output folder ``OUT``::

    OUT/frames/NAME.json     the fruits of one frame (written atomically as each frame finishes)
    OUT/overlays/NAME.png    the frame with each fruit's outline, id and diameter
    OUT/clouds/NAME.ply      the fruits' points (coloured by fruit) and their fitted spheres
    OUT/fruits.json          every fruit of every frame, the pomona version, the resolved options,
                             ``failed_frames``: the frames skipped, ``{"frame", "error"}`` each,
                             and ``instances_without_depth``: fruit-coloured regions with no depth
                             to locate them (outside the depth camera's view, depth holes)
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


def run_sequence(
    frames: Iterable[RGBDFrameRef | RGBDFrame],
    out_dir: str | Path,
    *,
    config: RGBDConfig | None = None,
    redo: bool = False,
    progress: ProgressFn | None = None,
    n_frames: int | None = None,
    rng_seed: int = 0,
    title: str = "pomona: fruits found",
) -> SequenceSummary:
    """Run the RGB-D road on every frame and write the output folder (module docstring).

    Args:
        frames: frames to read lazily (:class:`RGBDFrameRef`) or frames in memory.
        out_dir: the output folder.
        config: options of the road.
        redo: process frames again even when a result with the same options exists.
        progress: called as ``progress(done, total, frame_name)`` after each frame.
        n_frames: the total for ``progress`` when ``frames`` has no length.
        rng_seed: seed of the random parts (K-means samples, RANSAC); frame ``i`` uses
            ``rng_seed + i``, so a resumed run gives the same results as an uninterrupted one.
    """
    cfg = config or RGBDConfig()
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise InputError(f"output {out} exists and is not a folder")
    (out / "frames").mkdir(parents=True, exist_ok=True)
    options = config_dict(cfg)
    segmenter = make_segmenter(cfg.segmenter, **cfg.segmenter_options)
    frames = list(frames)
    total = n_frames or len(frames)
    records: list[dict] = []
    done, reused, failed = [], [], []
    no_depth = 0
    times: dict[str, float] = {}
    for i, item in enumerate(frames):
        name = item.name
        path = out / "frames" / f"{name}.json"
        if not redo and path.exists():
            try:
                prev = json.loads(path.read_text())
                if prev.get("options") == options:
                    if not isinstance(prev["fruits"], list):
                        raise TypeError("'fruits' is not a list")
                    records += prev["fruits"]
                    no_depth += int(prev.get("instances_without_depth", 0))
                    reused.append(name)
                    log.info("frame %s: done in an earlier run, skipped", name)
                    if progress:
                        progress(i + 1, total, name)
                    continue
                log.info("frame %s: earlier result made with other options, processing", name)
            except (OSError, ValueError, KeyError, TypeError, AttributeError):
                log.warning("frame %s: unreadable previous result, processing again", name)
        try:
            frame = item.load() if isinstance(item, RGBDFrameRef) else item
            result = process_frame(
                frame.color,
                frame.depth_m,
                frame.intrinsics,
                config=cfg,
                segmenter=segmenter,
                name=name,
                rng=rng_seed + i,
            )
        except PomonaError as exc:
            log.warning("frame %s skipped: %s", name, exc)
            failed.append((name, str(exc)))
            if progress:
                progress(i + 1, total, name)
            continue
        except Exception as exc:  # a bug on one frame must not lose the others' results
            msg = f"unexpected {type(exc).__name__}: {exc} (a bug; please report it)"
            log.warning("frame %s skipped: %s", name, msg, exc_info=log.isEnabledFor(logging.DEBUG))
            failed.append((name, msg))
            if progress:
                progress(i + 1, total, name)
            continue
        recs = fruit_records(result)
        _write_frame_outputs(out, frame, result, recs)
        write_json_atomic(
            path,
            to_jsonable(
                {
                    "frame": name,
                    "options": options,
                    "fruits": recs,
                    "instances": result.n_instances,
                    "instances_without_depth": result.n_no_depth,
                    "timings": result.timings,
                }
            ),
        )
        for k, v in result.timings.items():
            times[k] = times.get(k, 0.0) + v
        records += recs
        no_depth += result.n_no_depth
        done.append(name)
        if progress:
            progress(i + 1, total, name)
    failed_doc = [{"frame": n, "error": e} for n, e in failed]
    extra = {"failed_frames": failed_doc, "instances_without_depth": no_depth}
    write_results(out, records, options=options, extra=extra)
    write_run_report(out, n_frames=len(done) + len(reused), title=title)
    return SequenceSummary(
        tuple(records), tuple(done), tuple(reused), tuple(failed), times, no_depth
    )
