"""The video road on generated phone videos: counts, sizes, scale, calibration, time per stage.

Run: ``.venv/bin/python benchmarks/bench_video.py [--set validation|heldout|both] [--seconds 6]
[--seeds S ...] [--resolution 640x360] [--work DIR] [--runs DIR] [--skip-baseline]
[--weights MODEL [--min-score S]]``

Videos: ``pomona synth video`` walks (30 fps, a 90-degree arc at 1.5 m with hand wobble, roll,
shake and motion-blurred frames; ArUco boards of 100 mm markers in front of the canopy; touching
fruits; a fifth of the fruits untextured; red and bicoloured apples, the colours a colour
segmenter is for, as in ``bench_rgbd.py``). Two sets of seeds: ``validation`` (1, 2: the videos the
road's settings were looked at on) and ``heldout`` (101, 102: made apart, run only to report);
``--seeds`` runs other seeds as a set (more validation videos, rendered alike).
Each video is rendered once into ``--work`` (reused by later runs).

Rows per video, all on the same keyframes' poses from pycolmap (the camera's intrinsics given,
as a phone's EXIF would; ``self-cal`` rows let SfM calibrate the camera itself, the markers'
focal length off: ``bench_video_scale.py`` compares the two):

* ``road``: ``pomona video`` as a user runs it: Apple3D's keyframe rule, the colour (L*a*b*
  K-means) segmenter, marker scale, association, each fruit's size from its outlines;
* ``road (Mask R-CNN)`` (with ``--weights``): the road with a trained colour-only Mask R-CNN
  (``benchmarks/train_video.py``: walks of seeds 3000-3011) as its segmenter
  (``pomona video --segmenter maskrcnn --weights MODEL``) at its default least score 0.5 (0.3 and
  0.7 on the validation videos: DECISIONS.md), and its inference time per keyframe on one torch
  thread;
* ``road, true masks``: the same with the true instance masks (the 3D stages alone);
* ``every 4th frame``: the paper's frame choice (``--every``) with the true masks;
* ``road, dense``: the road with ``--dense`` (OpenCV SGBM points refine the counted fruits'
  sizes; about 40 s more a 640x360 video);
* ``paper RANSAC``: Apple3D's sizing: OpenCV SGBM dense points of the true masks fused over the
  keyframe pairs, multi-sphere RANSAC (3 mm inlier distance, 6 mm sampling, support = points per
  fruit / 3) on the fused cloud (``pomona.video.paper_spheres``), spheres matched to the truth the same
  way; ``paper LSF``: the paper's least-squares sphere on the same cloud, one per fruit on the
  points of that fruit's instances (the fruits as the true-mask row associates them).

* ``outline`` (only when asked, with ``truth``): the fruit-outline stage alone on the true-mask
  row's tracks, the spheroid's analytic Jacobian against forward differences (CPU seconds, and
  the largest difference between the two fits).

Figures (``pomona.eval.video``): count precision / recall / F1 (truths seen in 2+ keyframes),
diameter RMSE over matched fruits and over those seen in 5+ keyframes, bias, centre error, scale
error, and the stated uncertainty's calibration (RMS of error / std; share within 2 std).
Apple3D's Tables 1-2 (its own protocol on synthetic clouds) are printed from ``bench_fit.py``.
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from pomona.eval.video import (
    VideoRun,
    evaluate_video,
    read_video_run,
    read_video_truth,
)
from pomona.io.video_outputs import write_video_outputs
from pomona.pipelines.video import (
    VideoConfig,
    dense_cloud,
    keyframe_views,
    run_video,
)
from pomona.synth.video import VideoSpec, write_video_dataset
from pomona.video.dense import DenseConfig
from pomona.video.scale import ScaleConfig
from pomona.video.undistort import Undistort, undistorter

SETS = {"validation": (1, 2), "heldout": (101, 102)}


def make_video(
    work: Path,
    seed: int,
    seconds: float,
    resolution: tuple[int, int],
    ball_mm: float | None = None,
) -> Path:
    """The generated video of ``seed`` in ``work`` (rendered once, then reused); with
    ``ball_mm`` a reference ball of that diameter in the canopy."""
    tag = "red-bicolor" if ball_mm is None else f"ball{ball_mm:g}"
    d = work / f"video_{seed}_{seconds:g}s_{resolution[0]}x{resolution[1]}_{tag}"
    if not (d / "truth.json").exists():
        spec = VideoSpec(
            seconds=seconds,
            fps=30,
            seed=seed,
            resolution=resolution,
            cultivars=("red", "bicolor"),
            ball_diameter_m=None if ball_mm is None else ball_mm / 1000,
        )
        write_video_dataset(d, spec)
    return d


def run_row(video: Path, out: Path, cfg: VideoConfig, intrinsics: Path | None):
    t0 = time.perf_counter()
    res = run_video(video / "video.mp4", out, cfg, intrinsics)
    write_video_outputs(out, res, options={}, frame_names=True, title=out.name)
    wall = time.perf_counter() - t0
    m = evaluate_video(read_video_run(out), read_video_truth(video / "truth.json"))
    return m, res, wall


def _track_labels(cloud, tracks) -> np.ndarray:
    """(N,) the index of the counted fruit whose track holds the instance each point of the
    cloud was measured in (-1: none)."""
    owner = {(v, i + 1): k for k, t in enumerate(tracks) for v, i in t.members}
    pairs = cloud.labels.tolist()
    return np.array([owner.get((v, i), -1) for v, i in pairs], dtype=np.int64)


def _sphere_run(rec, kf, spheres) -> VideoRun:
    """The spheres (centre, radius; metres) as a run of the road's keyframes, without
    uncertainty."""
    cams = {kf.names[kf.files.index(f)]: rec.center(f) for f in rec.names}
    axes = {kf.names[kf.files.index(f)]: rec.cam_from_world[f][2, :3] for f in rec.names}
    n = len(spheres)
    return VideoRun(
        cams,
        axes,
        np.array([s.center for s in spheres]).reshape(-1, 3),
        np.full((n, 3), np.nan),
        np.array([2 * s.radius for s in spheres]),
        np.full(n, np.nan),
        np.ones(n),
    )


def paper_row(video: Path, res) -> tuple:
    """Apple3D's sizing on the road's keyframes and poses: SGBM dense points of the (true)
    masks fused over keyframe pairs, then multi-sphere RANSAC on the fused cloud, and the
    paper's least-squares sphere (LSF) per fruit on the points of that fruit's instances (the
    fruits as the road associates them); scored like the road (the spheres carry no
    uncertainty, so no calibration figure). Returns the RANSAC and the LSF metrics, the
    seconds and the fused points."""
    from pomona.video.paper_spheres import (
        paper_lsq_spheres,
        paper_ransac_spheres,
        points_per_fruit,
    )

    rec, kf = res.reconstruction, res.keyframes
    # res.instances are on the undistorted keyframes already.
    views, files = keyframe_views(rec, kf, res.instances, Undistort(None))
    t0 = time.perf_counter()
    cloud, dviews = dense_cloud(rec, views, files, kf, undistorter(rec), DenseConfig())
    spheres, lsq = [], []
    if cloud is not None and len(cloud):
        spheres = paper_ransac_spheres(cloud, points_per_fruit(cloud, dviews))
        lsq = list(paper_lsq_spheres(cloud, _track_labels(cloud, res.tracks)).values())
    wall = time.perf_counter() - t0
    truth = read_video_truth(video / "truth.json")
    m = evaluate_video(_sphere_run(rec, kf, spheres), truth)
    m_lsq = evaluate_video(_sphere_run(rec, kf, lsq), truth)
    return m, m_lsq, wall, 0 if cloud is None else len(cloud)


def outline_row(res) -> str:
    """The fruit-outline stage alone, timed on the true-mask row's tracks: each track's outline
    fit with the spheroid's analytic Jacobian and with forward differences (the earlier way),
    and how far apart the two fits' sizes and centres come out."""
    from pomona.video.associate import outline_observations
    from pomona.video.outline import OutlineConfig, fit_outline_sphere

    views, _ = keyframe_views(res.reconstruction, res.keyframes, res.instances, Undistort(None))
    obs = [outline_observations(t, views, res.tracks) for t in res.tracks]
    fits, cpu = {}, {}
    for name, cfg in (
        ("analytic", OutlineConfig()),
        ("differences", OutlineConfig(numeric_jacobian=True)),
    ):
        t0 = time.process_time()
        fits[name] = [fit_outline_sphere(o, cfg) for o in obs]
        cpu[name] = time.process_time() - t0
    dd = max(abs(a.diameter - b.diameter) for a, b in zip(*fits.values(), strict=True))
    dc = max(np.linalg.norm(a.center - b.center) for a, b in zip(*fits.values(), strict=True))
    return (
        f"{len(obs)} fits: analytic Jacobian {cpu['analytic']:.1f} s CPU, forward differences "
        f"{cpu['differences']:.1f} s ({cpu['differences'] / cpu['analytic']:.2f}x); largest "
        f"difference: diameter {dd * 1e3:.3f} mm, centre {dc * 1e3:.3f} mm"
    )


def infer_time(cfg: VideoConfig, out: Path) -> str:
    """The Mask R-CNN's inference time per keyframe on one torch thread (median over the run's
    keyframes in ``out/keyframes/``), the model loaded once beforehand."""
    import torch

    from pomona.io.rgbd import read_color
    from pomona.segment2d import make_segmenter

    seg = make_segmenter("maskrcnn", weights=cfg.weights)
    files = sorted((out / "keyframes").glob("*.*"))
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    times = []
    try:
        seg.segment(read_color(files[0]))
        for f in files:
            image = read_color(f)
            t0 = time.perf_counter()
            seg.segment(image)
            times.append(time.perf_counter() - t0)
    finally:
        torch.set_num_threads(threads)
    h, w = image.shape[:2]
    return f"{1000 * np.median(times):.0f} ms a {w}x{h} keyframe (median of {len(times)})"


def _fmt(m, wall: float | None) -> str:
    f = m.as_dict()
    return (
        f"P {f['precision']:.3f} R {f['recall']:.3f} F1 {f['f1']:.3f} | "
        f"RMSE {f['diameter_rmse_mm']:.2f} mm (5+ views {f['sized_diameter_rmse_mm']:.2f}, "
        f"n {f['n_sized']}) bias {f['diameter_bias_mm']:+.2f} | centre {f['center_error_mm']:.1f} mm "
        f"(relative {f['center_error_relative_mm']:.1f})"
        f" | scale {100 * f['scale_error']:+.2f} % | z {f['error_over_std_rms']:.2f}, "
        f"{100 * f['within_2std']:.0f} % in 2 std"
        + (f" | {wall:.0f} s" if wall is not None else "")
    )


def _hold(runs: Path):
    """An exclusive lock on the runs folder (held while the process lives), or None when another
    process holds it: two benchmarks writing the same run folders would mix their outputs."""
    import fcntl

    runs.mkdir(parents=True, exist_ok=True)
    f = open(runs / ".lock", "w")  # noqa: SIM115 (held open for the process's life)
    try:
        fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        f.close()
        return None
    return f


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--set", choices=["validation", "heldout", "both"], default="both")
    ap.add_argument("--seconds", type=float, default=6.0)
    ap.add_argument("--resolution", default="640x360")
    ap.add_argument("--work", default="/tmp/pomona-bench-video")
    ap.add_argument(
        "--runs",
        default=None,
        help="folder of the rows' run outputs, reused by later runs whose inputs and settings are "
        "unchanged (default WORK/runs); one benchmark at a time may use it",
    )
    ap.add_argument(
        "--seeds",
        type=int,
        nargs="+",
        default=None,
        help="run these seeds as the chosen --set instead of its own list (more validation "
        "videos: seeds 3, 4, ...; 101, 102 stay held out)",
    )
    ap.add_argument("--skip-baseline", action="store_true")
    ap.add_argument(
        "--rows",
        default=None,
        help="only these rows, comma-separated keys: road, maskrcnn (needs --weights), truth, "
        "selfcal, every4, dense (the road with --dense), and outline "
        "(the outline stage timed on the truth row's tracks, analytic Jacobian against forward "
        "differences; needs truth) (default all but outline; maskrcnn with --weights)",
    )
    ap.add_argument(
        "--weights", default=None, help="a trained Mask R-CNN (.pt) for the maskrcnn row"
    )
    ap.add_argument(
        "--min-score", type=float, default=None, help="the maskrcnn row's least instance score"
    )
    ap.add_argument(
        "--skip-tables", action="store_true", help="leave out Apple3D's Tables 1-2 (bench_fit.py)"
    )
    args = ap.parse_args(argv)
    if args.rows and "maskrcnn" in args.rows.split(",") and args.weights is None:
        ap.error("the maskrcnn row needs --weights MODEL (benchmarks/train_video.py makes one)")
    if args.seeds is not None:
        if args.set == "both":
            ap.error("--seeds needs --set validation or --set heldout")
        seeds = tuple(args.seeds)
        if args.set == "validation" and set(seeds) & set(SETS["heldout"]):
            ap.error(f"seeds {SETS['heldout']} are held out: not for --set validation")
        if args.set == "heldout" and not set(seeds) <= set(SETS["heldout"]):
            ap.error(f"--set heldout takes only the held-out seeds {SETS['heldout']}")
    else:
        seeds = None
    w, h = (int(v) for v in args.resolution.lower().split("x"))
    work = Path(args.work)
    runs = Path(args.runs) if args.runs else work / "runs"
    lock = _hold(runs)
    if lock is None:
        print(
            f"another bench_video.py run is using {runs}; give this one --runs DIR", file=sys.stderr
        )
        return 2
    sets = list(SETS) if args.set == "both" else [args.set]
    print(f"video road benchmark: {args.seconds:g} s at 30 fps, {w}x{h}; work {work}")
    for name in sets:
        pooled: dict[str, list] = {}
        set_seeds = seeds if seeds is not None else SETS[name]
        for seed in set_seeds:
            video = make_video(work, seed, args.seconds, (w, h))
            intr = video / "intrinsics.json"
            base = VideoConfig(scale=ScaleConfig(marker_side_m=0.1))
            rows = {
                "road": (base, intr),
                "road (Mask R-CNN)": (
                    replace(
                        base, segmenter="maskrcnn", weights=args.weights, min_score=args.min_score
                    ),
                    intr,
                ),
                "road, true masks": (replace(base, masks_dir=str(video / "instances")), intr),
                "road, true masks, self-cal": (
                    replace(base, masks_dir=str(video / "instances"), calibration=None),
                    None,
                ),
                "every 4th frame, true masks": (
                    replace(base, masks_dir=str(video / "instances"), every_nth=4),
                    intr,
                ),
                "road, dense": (replace(base, dense=DenseConfig()), intr),
            }
            timing = args.rows is not None and "outline" in args.rows.split(",")
            if args.rows:
                names = ("road", "maskrcnn", "truth", "selfcal", "every4", "dense")
                keys = dict(zip(names, rows, strict=True))
                rows = {keys[k]: rows[keys[k]] for k in args.rows.split(",") if k != "outline"}
            elif args.weights is None:
                del rows["road (Mask R-CNN)"]
            for row, (cfg, intrinsics) in rows.items():
                out = runs / f"{video.name}_{_slug(row)}"
                m, res, wall = run_row(video, out, cfg, intrinsics)
                pooled.setdefault(row, []).append(m)
                if row == "road, true masks":
                    truth_res = res
                times = ", ".join(f"{k} {v:.0f}" for k, v in res.times.items())
                print(
                    f"[{name} seed {seed}] {row:30s} {_fmt(m, wall)} | keyframes "
                    f"{len(res.keyframes.names)} | stages s: {times}"
                )
                sys.stdout.flush()
                if row == "road (Mask R-CNN)":
                    print(
                        f"[{name} seed {seed}] {'Mask R-CNN, one thread':30s} {infer_time(cfg, out)}"
                    )
            if timing and "road, true masks" in rows:
                print(
                    f"[{name} seed {seed}] {'outline stage, true masks':30s} {outline_row(truth_res)}"
                )
            if not args.skip_baseline and "road, true masks" in rows:
                m, m_lsq, wall, n_pts = paper_row(video, truth_res)
                pooled.setdefault("paper RANSAC, true masks", []).append(m)
                pooled.setdefault("paper LSF, true masks", []).append(m_lsq)
                print(
                    f"[{name} seed {seed}] {'paper RANSAC, true masks':30s} {_fmt(m, wall)} | "
                    f"{n_pts} fused points"
                )
                print(f"[{name} seed {seed}] {'paper LSF, true masks':30s} {_fmt(m_lsq, None)}")
        print(f"\n{name} set, pooled over seeds {set_seeds}:")
        for row, ms in pooled.items():
            print(f"  {row:30s} {_pooled(ms)}")
        print()
    if not args.skip_tables:
        sys.path.insert(0, str(Path(__file__).parent))
        import bench_fit

        print("Apple3D's own protocol on synthetic clouds (bench_fit.py):")
        bench_fit.table1()
        bench_fit.table2()
    return 0


def _slug(row: str) -> str:
    """A row's run folder name: "road, true masks" -> "road_true_masks"."""
    return row.replace(" ", "_").replace(",", "").replace("(", "").replace(")", "")


def _pooled(ms) -> str:
    n_t = sum(m.n_true for m in ms)
    n_p = sum(m.n_pred for m in ms)
    n_m = sum(m.n_matched for m in ms)
    err = np.concatenate([m.errors for m in ms])
    std = np.concatenate([m.stds for m in ms])
    views = np.concatenate([m.true_views for m in ms])
    z = err / np.maximum(std, 1e-9)
    p, r = n_m / max(n_p, 1), n_m / max(n_t, 1)
    f1 = 2 * p * r / (p + r) if p + r else 0.0
    rmse = float(np.sqrt(np.mean(err**2))) * 1000
    rmse5 = float(np.sqrt(np.mean(err[views >= 5] ** 2))) * 1000
    scale = np.mean([abs(m.scale_error) for m in ms]) * 100
    w = np.array([m.n_matched for m in ms], float)
    centre = [np.average([getattr(m, k) for m in ms], weights=w) * 1000 if w.sum() else np.nan
              for k in ("center_error", "center_error_relative")]  # fmt: skip
    return (
        f"P {p:.3f} R {r:.3f} F1 {f1:.3f} | RMSE {rmse:.2f} mm (5+ views {rmse5:.2f}) | "
        f"MAE {np.mean(np.abs(err)) * 1000:.2f} mm, median {np.median(np.abs(err)) * 1000:.2f}, "
        f"bias {np.mean(err) * 1000:+.2f} | centre {centre[0]:.1f} mm (relative {centre[1]:.1f}) | "
        f"|scale| {scale:.2f} % | "
        f"z {np.sqrt(np.mean(z**2)):.2f}, {100 * np.mean(np.abs(z) <= 2):.0f} % in 2 std "
        f"(n {len(err)})"
    )


if __name__ == "__main__":
    sys.exit(main())
