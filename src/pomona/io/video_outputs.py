"""What ``pomona video`` writes: the fruits, the cameras, the scale, the clouds and the report.

Layout of ``OUT``::

    fruits.json, fruits.csv   one record per fruit (:mod:`pomona.io.records`), world frame
    cameras.json              {"intrinsics" (with its "source"), "units",
                              "frames": [{"image", "R", "t"}]}: x_cam = R @ x_world + t,
                              metres (model units without a scale)
    scale.json                how the metric scale was found (:class:`ScaleResult.to_json`)
    clouds/sparse.ply         the SfM points, world frame
    clouds/fruits.ply         each fruit's fitted sphere as a mesh, world frame
    overlays/NAME.jpg         keyframes with the fruit masks and the spheres reprojected
    report.html               counts, sizes, classes, keyframes, the camera path, times

Without a metric scale the records' lengths are model units: their rows then say so
(``units: "model"``) and carry ``diameter_model`` / ``center_model`` instead of any millimetres,
so no file holds a size that looks metric and is not.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from pomona.grading import grade, grade_std
from pomona.io.atomic import write_json_atomic
from pomona.io.pointcloud import merge_meshes, sphere_mesh, write_ply
from pomona.io.records import records_to_json
from pomona.io.results import write_results
from pomona.video.result import VideoResult

_METRIC_ONLY = ("center_std_mm", "diameter_mm", "diameter_std_mm", "radius_mm", "size_class")


def _model_unit_row(row: dict) -> dict:
    out = {k: v for k, v in row.items() if k not in _METRIC_ONLY and k != "center_m"}
    out["units"] = "model"
    out["center_model"] = row["center_m"]
    out["diameter_model"] = row["diameter_mm"] / 1000
    out["diameter_std_model"] = row["diameter_std_mm"] / 1000
    return out


def fruit_rows(result: VideoResult) -> list[dict]:
    """The ``fruits.json`` rows of a video run (model units when it has no scale)."""
    rows = records_to_json(result.records)
    if result.scale.world_from_model is None:
        rows = [_model_unit_row(r) for r in rows]
    return rows


def camera_doc(result: VideoResult, frame_names: bool) -> dict:
    """``cameras.json`` of the run's world-frame reconstruction; ``frame_names``: name each camera by its frame (a video's
    ``frame_NNNNN``) rather than its image file."""
    rec = result.reconstruction
    intr = dict(rec.intrinsics.to_open3d_dict())
    intr["camera_model"] = rec.camera_model
    intr["dist_coeffs"] = [float(v) for v in rec.dist_coeffs]
    intr["source"] = result.scale.intrinsics_source  # file, exif, markers or self-calibrated
    doc = {
        "intrinsics": intr,
        "units": "m" if result.scale.world_from_model is not None else "model",
        "frames": [
            {"image": n, "R": P[:, :3].tolist(), "t": P[:, 3].tolist()}
            for n, P in ((n, rec.cam_from_world[n]) for n in rec.names)
        ],
    }
    if frame_names:
        by_file = dict(zip(result.keyframes.files, result.keyframes.names, strict=True))
        for f in doc["frames"]:
            f["image"] = by_file.get(f["image"], f["image"])
    return doc


def summary(result: VideoResult) -> dict:
    """The ``video`` entry of ``fruits.json``: what was seen and counted."""
    kf, rec = result.keyframes, result.reconstruction
    d_mm = [r.diameter * 1000 for r in result.records]
    metric = result.scale.world_from_model is not None
    return {
        "frames": kf.n_frames,
        "keyframes": len(kf.names),
        "keyframe_counts": kf.counts,
        "registered": rec.n_registered,
        "camera": result.camera_note,
        "camera_model": rec.camera_model,
        "fruits": len(result.records),
        "single_view_fruits": result.single_view,
        "unsized_fruits": result.unsized,
        "size_classes": grade(d_mm) if metric else None,
        "size_class_std": grade_std(d_mm, [r.diameter_std * 1000 for r in result.records])
        if metric
        else None,
        "units": "m" if metric else "model",
        "timings_s": result.times,
        "reused": list(result.reused),
    }


def _write_clouds(out: Path, result: VideoResult) -> None:
    rec = result.reconstruction
    if len(rec.points):
        write_ply(out / "clouds" / "sparse.ply", rec.points, colors=rec.colors)
    if result.records:
        meshes = [sphere_mesh(r.center, r.radius) for r in result.records]
        verts, faces = merge_meshes(meshes)
        write_ply(out / "clouds" / "fruits.ply", verts, faces=faces)


def write_video_outputs(
    out: str | Path, result: VideoResult, *, options: dict, frame_names: bool, title: str
) -> dict[str, Path]:
    """Write every output of a video run into ``out`` (layout above), each file atomically.
    Returns the main paths by name."""
    from pomona.report.video import write_overlays, write_video_report

    out = Path(out)
    jpath, cpath = write_results(
        out,
        fruit_rows(result),
        options=options,
        extra={"video": summary(result), "scale": result.scale.to_json()},
    )
    write_json_atomic(out / "cameras.json", camera_doc(result, frame_names))
    write_json_atomic(out / "scale.json", result.scale.to_json())
    _write_clouds(out, result)
    overlays = write_overlays(out / "overlays", result)
    report = out / "report.html"
    write_video_report(report, result, [p.relative_to(out).as_posix() for p in overlays], title)
    return {"json": jpath, "csv": cpath, "report": report, "cameras": out / "cameras.json"}


def sphere_limb(center, radius: float, cam_from_world: np.ndarray, n: int = 72) -> np.ndarray:
    """(n, 3) world points of the circle where a camera's rays touch a sphere: its outline in
    that camera's image, once projected."""
    c = np.asarray(center, float)
    eye = -cam_from_world[:, :3].T @ cam_from_world[:, 3]
    v = c - eye
    dist = float(np.linalg.norm(v))
    if dist <= radius:
        return np.zeros((0, 3))
    axis = v / dist
    centre = eye + v * (1 - radius**2 / dist**2)
    rho = radius * np.sqrt(1 - radius**2 / dist**2)
    a = np.cross(axis, [0.0, 0.0, 1.0] if abs(axis[2]) < 0.9 else [1.0, 0.0, 0.0])
    a /= np.linalg.norm(a)
    b = np.cross(axis, a)
    t = np.linspace(0, 2 * np.pi, n, endpoint=False)
    return centre + rho * (np.cos(t)[:, None] * a + np.sin(t)[:, None] * b)
