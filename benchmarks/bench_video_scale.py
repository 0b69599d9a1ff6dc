"""The video road's metric scale and camera: markers against a reference ball, and the focal
length from the markers against SfM's self-calibration and the true intrinsics.

Run: ``.venv/bin/python benchmarks/bench_video_scale.py [--seeds 1 2] [--seconds 6]
[--resolution 640x360] [--ball-mm 67] [--work DIR] [--rows scale,camera]``

Videos: ``pomona synth video`` as in ``bench_video.py`` (30 fps, a 90-degree walk at 1.5 m with
hand wobble, roll, shake and motion-blurred frames; four 100 mm ArUco markers; red and
bicoloured apples) with a magenta reference ball of ``--ball-mm`` in front of the canopy, each
rendered once into ``--work``.

Rows (``scale``): the colour road (its segmenter finds the magenta ball as a fruit in every
keyframe: is it counted?) with the true intrinsics; on its SfM model the scale from the markers
only, the ball only, and both (inverse-variance), and each alone on the same keyframes' lossless
PNG frames (what the mp4 coding costs); the error against the truth (the similarity of the
model's camera centres onto the true ones) and the stated relative std.

Rows (``camera``): the whole road with the true masks, the intrinsics (a) given (the truth),
(b) the markers' focal length as a fixed pinhole, (c) the markers' focal length refined by the
SfM, (d) SfM's self-calibration (markers off); the focal error, the scale error and the diameter
RMSE (``pomona.eval.video``).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from bench_video import make_video  # the same videos, rendered once into --work
from pomona.eval.video import evaluate_video, read_video_run, read_video_truth, umeyama
from pomona.io.video_outputs import write_video_outputs
from pomona.pipelines.video import VideoConfig, choose_keyframes, find_scale, run_video
from pomona.video.ball import BallConfig
from pomona.video.calibrate import MarkerCalibrationConfig
from pomona.video.frames import open_frames
from pomona.video.scale import ScaleConfig
from pomona.video.sfm import load_reconstruction


def true_metres_per_unit(rec, truth: dict) -> float:
    """Metres per model unit of ``rec``: the similarity of its camera centres onto the true."""
    by_name = {f"{f['name']}.png": np.array(f["world_from_cam"])[:3, 3] for f in truth["frames"]}
    names = [n for n in rec.names if n in by_name]
    return umeyama(
        np.array([rec.center(n) for n in names]), np.array([by_name[n] for n in names])
    ).scale


def scale_rows(video: Path, work: Path, ball_m: float) -> list[tuple]:
    truth = json.loads((video / "truth.json").read_text())
    out = work / "runs" / f"{video.name}_given"
    cfg = VideoConfig(scale=ScaleConfig(marker_side_m=0.1), ball=BallConfig(diameter_m=ball_m))
    road = run_video(video / "video.mp4", out, cfg, video / "intrinsics.json")
    write_video_outputs(out, road, options={}, frame_names=True, title=out.name)
    c_ball = road.scale.world_from_model[:3, :3] @ road.scale.ball_sphere[0]
    c_ball = c_ball + road.scale.world_from_model[:3, 3]
    near = [r for r in road.records if np.linalg.norm(r.center - c_ball) < ball_m]
    print(
        f"[{video.name}] colour road with the ball: {len(road.records)} fruits, "
        f"{len(near)} within a ball diameter of the ball's centre (the ball counted as fruit)"
    )
    rec = load_reconstruction(out / "sfm" / "model")
    kf, _ = choose_keyframes(open_frames(video / "video.mp4"), cfg, out)
    s_true = true_metres_per_unit(rec, truth)
    rows = []
    lossless = replace(kf, image_dir=video / "frames")  # the same keyframes, not mp4-coded
    for name, sc, bc, frames in (
        ("markers only", ScaleConfig(marker_side_m=0.1), BallConfig(), kf),
        ("ball only", ScaleConfig(), BallConfig(diameter_m=ball_m), kf),
        ("markers + ball", ScaleConfig(marker_side_m=0.1), BallConfig(diameter_m=ball_m), kf),
        ("markers, PNG", ScaleConfig(marker_side_m=0.1), BallConfig(), lossless),
        ("ball, PNG", ScaleConfig(), BallConfig(diameter_m=ball_m), lossless),
    ):
        t0 = time.perf_counter()
        res, _ = find_scale(rec, frames, sc, bc)
        wall = time.perf_counter() - t0
        err = res.metres_per_unit / s_true - 1 if res.metres_per_unit else float("nan")
        rel = res.relative_std if res.relative_std else float("nan")
        n_ball = len(res.ball["keyframes"]) if res.ball else 0
        rows.append((name, err, rel, n_ball, res.warning, wall))
    return rows


def camera_rows(video: Path, work: Path, ball_m: float) -> list[tuple]:
    f_true = json.loads((video / "intrinsics.json").read_text())["intrinsic_matrix"][0]
    base = VideoConfig(scale=ScaleConfig(marker_side_m=0.1), masks_dir=str(video / "instances"))
    variants = {
        "given (true)": (base, video / "intrinsics.json"),
        "markers focal, fixed": (base, None),
        "markers focal, SfM refines": (
            replace(base, calibration=MarkerCalibrationConfig(refine_in_sfm=True)),
            None,
        ),
        "SfM self-calibrated": (replace(base, calibration=None), None),
    }
    truth = read_video_truth(video / "truth.json")
    rows = []
    for name, (cfg, intr) in variants.items():
        out = (
            work / "runs" / f"{video.name}_{name.split()[0]}{'_refine' if 'refine' in name else ''}"
        )
        t0 = time.perf_counter()
        res = run_video(video / "video.mp4", out, cfg, intr)
        write_video_outputs(out, res, options={}, frame_names=True, title=out.name)
        wall = time.perf_counter() - t0
        m = evaluate_video(read_video_run(out), truth)
        f = res.reconstruction.intrinsics.fx
        rmse = float(np.sqrt(np.mean(m.errors**2))) * 1000 if len(m.errors) else float("nan")
        rows.append((name, f / f_true - 1, m.scale_error, rmse, len(m.errors), wall))
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--seconds", type=float, default=6.0)
    ap.add_argument("--resolution", default="640x360")
    ap.add_argument("--ball-mm", type=float, default=67.0)
    ap.add_argument("--work", default="/tmp/pomona-bench-video-scale")
    ap.add_argument("--rows", default="scale,camera")
    ap.add_argument(
        "--videos",
        nargs="*",
        default=[],
        help="generated video folders to run as well (camera rows; scale rows need a ball)",
    )
    args = ap.parse_args(argv)
    w, h = (int(v) for v in args.resolution.lower().split("x"))
    work = Path(args.work)
    rows = args.rows.split(",")
    ball_m = args.ball_mm / 1000
    print(f"video scale benchmark: {args.seconds:g} s at 30 fps, {w}x{h}, ball {args.ball_mm:g} mm")
    pooled: dict[str, list] = {}
    videos = [(s, make_video(work, s, args.seconds, (w, h), args.ball_mm)) for s in args.seeds]
    videos += [(Path(v).name, Path(v)) for v in args.videos]
    for seed, video in videos:
        if "scale" in rows and json.loads((video / "truth.json").read_text()).get("ball"):
            for name, err, rel, n_ball, warn, wall in scale_rows(video, work, ball_m):
                pooled.setdefault(name, []).append(err)
                print(
                    f"[seed {seed}] scale from {name:16s} error {100 * err:+.3f} % | stated std "
                    f"{100 * rel:.3f} % | ball in {n_ball} keyframes | {wall:.1f} s"
                    + (f" | warning: {warn}" if warn else "")
                )
        if "camera" in rows:
            for name, ferr, serr, rmse, n, wall in camera_rows(video, work, ball_m):
                pooled.setdefault(name, []).append((ferr, serr, rmse))
                print(
                    f"[seed {seed}] camera {name:28s} focal error {100 * ferr:+.2f} % | scale "
                    f"error {100 * serr:+.3f} % | diameter RMSE {rmse:.2f} mm (n {n}) | {wall:.0f} s"
                )
        sys.stdout.flush()
    print("\nmean absolute over the seeds:")
    for name, v in pooled.items():
        a = np.abs(np.array(v, dtype=float))
        if a.ndim == 1:
            print(
                f"  scale from {name:16s} |error| {100 * a.mean():.3f} % (max {100 * a.max():.3f} %)"
            )
        else:
            print(
                f"  camera {name:28s} |focal error| {100 * a[:, 0].mean():.2f} % | |scale error| "
                f"{100 * a[:, 1].mean():.3f} % | diameter RMSE {a[:, 2].mean():.2f} mm"
            )
    return 0


if __name__ == "__main__":
    sys.exit(main())
