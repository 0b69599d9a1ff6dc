"""A run's ``report.html`` from its output folder: after ``pomona rgbd``, and again with the
evaluation against truth after ``pomona evaluate``."""

from __future__ import annotations

from pathlib import Path
from statistics import median

from pomona.eval.fruits import FruitMetrics
from pomona.io.records import records_from_json
from pomona.io.results import JSON_NAME, read_results
from pomona.report.html import write_report


def write_run_report(
    out_dir: str | Path,
    *,
    n_frames: int | None = None,
    metrics: FruitMetrics | None = None,
    title: str | None = None,
) -> Path:
    """Write ``out_dir/report.html`` from ``out_dir/fruits.json`` and its overlays; with
    ``metrics``, their table, the split rate and ``pr_curve.png`` (if present) too.

    ``n_frames``: frames processed (default: those with results in ``out_dir/frames``).
    Returns the path."""
    out = Path(out_dir)
    doc = read_results(out)
    fruits = records_from_json(doc["fruits"], where=str(out / JSON_NAME))
    overlays = sorted(f"overlays/{p.name}" for p in (out / "overlays").glob("*.png"))
    if n_frames is None:
        done = {p.stem for p in (out / "frames").glob("*.json")}
        n_frames = len({f.frame for f in fruits} | done)
    notes = []
    if metrics is not None and metrics.split_pairs:
        summary = metrics.split_summary()
        notes.append(summary[0].upper() + summary[1:] + ".")
    noise = [v for v in (doc.get("depth_noise_mm") or {}).values() if isinstance(v, (int, float))]
    if noise:
        notes.append(
            f"Depth noise measured on the fruit: median {median(noise):.1f} mm over "
            f"{len(noise)} frame(s) ({min(noise):.1f}-{max(noise):.1f} mm); the spheres' inlier "
            "distance follows it (time-of-flight cameras 1-2 mm, stereo ones several mm)."
        )
    sizing = (doc.get("options") or {}).get("sizing")
    if isinstance(sizing, dict) and "largest_width" in sizing:
        notes.append(
            "Sized with the field profile (a real sensor's masks and fruit at any angle: the "
            "outline's largest width, the doubt between a tall and a flat fruit stated)."
            if sizing["largest_width"]
            else "Sized with the ideal profile (masks that follow the fruit's colour edge, fruit "
            "hanging stem up, as on pomona's simulated ideal-sensor frames)."
        )
    failed = doc.get("failed_frames") or []
    if failed:
        notes.append(
            f"{len(failed)} frame(s) failed: "
            + "; ".join(f"{f['frame']}: {f['error']}" for f in failed)
        )
    path = out / "report.html"
    write_report(
        path,
        fruits,
        n_frames=n_frames,
        overlays=overlays,
        metrics_table=metrics.table() if metrics is not None else None,
        pr_curve="pr_curve.png"
        if metrics is not None and (out / "pr_curve.png").exists()
        else None,
        title=title or "pomona report",
        notes=notes,
    )
    return path
