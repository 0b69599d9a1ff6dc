"""``pomona synth``: write synthetic orchard data with ground truth.

- ``pomona synth rgbd``: RGB-D frames from a simulated sensor (colour, depth, intrinsics, COCO
  annotations, truth);
- ``pomona synth views``: a phone-video-like image sequence around one tree, with camera poses and
  ArUco markers;
- ``pomona synth video``: a handheld phone video (``.mp4`` and every frame) walked past one tree,
  with wobble, motion-blurred frames, ArUco markers, plain and textured fruit skins, and truth;
- ``pomona synth azure``: an Azure Kinect recording (``.mkv``, as ``k4arecorder`` writes it) of
  one tree, with truth: to try ``pomona rgbd REC.mkv`` without a device.
"""

from __future__ import annotations

import argparse
import logging

from pomona.errors import InputError
from pomona.synth.texture import APPLE_CULTIVARS

log = logging.getLogger(__name__)


# Image sizes the renderer is given: a few fruits need tens of pixels, and one frame of the
# largest fits in memory.
RESOLUTION_RANGE = (32, 8192)


def _resolution(text: str) -> tuple[int, int]:
    try:
        w, h = text.lower().split("x")
        w, h = int(w), int(h)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"resolution must look like 512x424, got '{text}'"
        ) from None
    lo, hi = RESOLUTION_RANGE
    if not (lo <= w <= hi and lo <= h <= hi):
        raise argparse.ArgumentTypeError(
            f"resolution {w}x{h}: width and height must be {lo} to {hi} pixels"
        )
    return w, h


def register(subparsers) -> None:
    from pomona.synth.render import LIGHTING_PRESETS
    from pomona.synth.sensors import SENSORS

    p = subparsers.add_parser("synth", help="write synthetic orchard data with ground truth")
    sub = p.add_subparsers(dest="synth_command", metavar="WHAT")

    r = sub.add_parser("rgbd", help="RGB-D frames from a simulated sensor, with truth")
    r.add_argument("--frames", type=int, default=3, help="number of frames (default 3)")
    r.add_argument(
        "--sensor", choices=sorted(SENSORS), default="kinect_v2", help="simulated sensor"
    )
    r.add_argument("--seed", type=int, default=0, help="seed of scene, poses and noise")
    r.add_argument("--out", required=True, help="output directory")
    r.add_argument(
        "--distance",
        type=float,
        nargs="+",
        default=[1.0, 1.2, 1.5],
        help="camera-to-row distances in metres, cycled over the frames (default 1.0 1.2 1.5)",
    )
    r.add_argument("--fruits", type=int, default=30, help="fruits on the tree (default 30)")
    r.add_argument("--leaves", type=int, default=600, help="leaves on the tree (default 600)")
    r.add_argument("--species", choices=["apple", "pomegranate", "mixed"], default="apple")
    r.add_argument(
        "--cultivars",
        nargs="+",
        choices=list(APPLE_CULTIVARS),
        default=list(APPLE_CULTIVARS),
        help="apple colours to draw from (default: all)",
    )
    r.add_argument("--lighting", choices=sorted(LIGHTING_PRESETS), default="cloudy")
    r.add_argument(
        "--resolution",
        type=_resolution,
        default=None,
        help="output WxH (default: the sensor's; e.g. 960x540 for Kinect v2 qhd)",
    )
    r.add_argument("--segmentation", choices=["rle", "polygon"], default="rle", help="COCO masks")
    r.add_argument(
        "--realism",
        choices=["ideal", "field"],
        default="ideal",
        help="ideal: the sensor model alone; field: a real ToF sensor's artefacts too (depth at "
        "its own resolution, shadow, mixed pixels, multipath, skin depth, systematic and "
        "registration errors, irregular fruit; pomona.synth.realism). Default ideal",
    )
    r.set_defaults(func=run_rgbd)

    a = sub.add_parser("azure", help="an Azure Kinect recording (.mkv) of one tree, with truth")
    a.add_argument("--frames", type=int, default=3, help="captures (default 3)")
    a.add_argument("--seed", type=int, default=0, help="seed of scene, poses and noise")
    a.add_argument("--out", required=True, help="output directory (recording.mkv, truth.json)")
    a.add_argument(
        "--distance", type=float, nargs="+", default=[1.0, 1.2, 1.5],
        help="camera-to-row distances in metres, cycled (default 1.0 1.2 1.5)",
    )  # fmt: skip
    a.add_argument("--fruits", type=int, default=30)
    a.add_argument("--leaves", type=int, default=600)
    a.add_argument("--species", choices=["apple", "pomegranate", "mixed"], default="apple")
    a.add_argument(
        "--cultivars", nargs="+", choices=list(APPLE_CULTIVARS), default=list(APPLE_CULTIVARS),
        help="apple colours to draw from (default: all)",
    )  # fmt: skip
    a.add_argument("--lighting", choices=sorted(LIGHTING_PRESETS), default="cloudy")
    a.add_argument("--ideal", action="store_true", help="no sensor noise (the geometry alone)")
    a.set_defaults(func=run_azure)

    v = sub.add_parser(
        "views", help="an image sequence around one tree, with poses and ArUco markers"
    )
    v.add_argument("--frames", type=int, default=24, help="number of images (default 24)")
    v.add_argument("--seed", type=int, default=0)
    v.add_argument("--out", required=True, help="output directory")
    v.add_argument(
        "--radius", type=float, default=1.5, help="distance of the path from the tree (m)"
    )
    v.add_argument("--arc", type=float, default=100.0, help="arc swept around the tree, degrees")
    v.add_argument("--fruits", type=int, default=30)
    v.add_argument("--leaves", type=int, default=600)
    v.add_argument("--markers", type=int, default=4, help="ArUco DICT_4X4_50 markers (default 4)")
    v.add_argument("--marker-size", type=float, default=0.1, help="marker edge in metres")
    v.add_argument("--lighting", choices=sorted(LIGHTING_PRESETS), default="cloudy")
    v.add_argument("--resolution", type=_resolution, default=(1280, 720), help="image WxH")
    v.set_defaults(func=run_views)
    _add_video(sub, sorted(LIGHTING_PRESETS))
    _add_orchard(sub)
    p.set_defaults(func=lambda args: _need_what(p))


def _add_video(sub, lightings: list[str]) -> None:
    d = _video_defaults()
    v = sub.add_parser(
        "video", help="a handheld phone video (.mp4 and frames) of one tree, with truth"
    )
    v.add_argument("--seconds", type=float, default=d.seconds, help="length (default %(default)s)")
    v.add_argument("--fps", type=float, default=d.fps, help="frames per second (default 30)")
    v.add_argument("--seed", type=int, default=0)
    v.add_argument("--out", required=True, help="output directory")
    v.add_argument(
        "--resolution", type=_resolution, default=d.resolution, help="frame WxH (default 960x540)"
    )
    v.add_argument("--hfov", type=float, default=d.hfov_deg, help="horizontal field of view, deg")
    v.add_argument(
        "--radius", type=float, default=d.radius_m, help="walk's distance from the tree (m)"
    )
    v.add_argument(
        "--arc", type=float, default=d.arc_deg, help="arc walked about the tree, degrees"
    )
    v.add_argument("--wobble", type=float, default=d.wobble_m, help="hand wobble, metres")
    v.add_argument("--roll", type=float, default=d.roll_deg, help="hand roll, degrees")
    v.add_argument("--blur-share", type=float, default=d.blur_share, help="share of blurred frames")
    v.add_argument(
        "--jerk", type=float, default=d.jerk_deg_s, help="hand's twitch at a blurred frame, deg/s"
    )
    v.add_argument(
        "--exposure", type=float, default=d.exposure_s, help="exposure of a blurred frame, s"
    )
    v.add_argument("--fruits", type=int, default=d.n_fruits)
    v.add_argument("--leaves", type=int, default=d.n_leaves)
    v.add_argument("--markers", type=int, default=d.n_markers, help="ArUco DICT_4X4_50 markers")
    v.add_argument("--marker-size", type=float, default=d.marker_size_m, help="marker edge, m")
    v.add_argument("--no-markers", action="store_true", help="no marker boards (--markers 0)")
    v.add_argument(
        "--ball-mm", type=float, default=None, help="a reference ball of this diameter, mm"
    )
    v.add_argument(
        "--ball-color", default=d.ball_color, help="the ball's colour (magenta, purple, blue)"
    )
    v.add_argument(
        "--plain-share", type=float, default=d.plain_share, help="share of untextured fruits"
    )
    v.add_argument(
        "--cultivars",
        nargs="+",
        default=list(d.cultivars),
        help="apple colours on the tree (default: all of red green yellow bicolor)",
    )
    v.add_argument("--lighting", choices=lightings, default=d.lighting)
    v.add_argument("--no-frames", action="store_true", help="write no frames/*.png (video only)")
    v.add_argument("--quiet", action="store_true", help="no progress bar")
    v.set_defaults(func=run_video)


def _video_defaults():
    from pomona.synth.video import VideoSpec

    return VideoSpec()


def _need_what(parser) -> int:
    parser.print_help()
    return 1


def run_rgbd(args) -> int:
    from pomona.synth.dataset import RGBDDatasetSpec, write_rgbd_dataset

    if args.frames < 1:
        raise InputError(f"--frames must be >= 1, got {args.frames}")
    spec = RGBDDatasetSpec(
        frames=args.frames,
        sensor=args.sensor,
        seed=args.seed,
        distances_m=tuple(args.distance),
        n_fruits=args.fruits,
        n_leaves=args.leaves,
        species=args.species,
        cultivars=tuple(args.cultivars),
        lighting=args.lighting,
        resolution=args.resolution,
        segmentation=args.segmentation,
        realism=args.realism,
    )
    doc = write_rgbd_dataset(args.out, spec)
    n_vis = sum(1 for f in doc["frames"] for t in f["fruits"] if t["visible_pixels"])
    print(
        f"wrote {len(doc['frames'])} {doc['sensor']} frames "
        f"({n_vis} visible fruit instances) to {args.out}"
    )
    return 0


def run_azure(args) -> int:
    from pomona.synth.k4a import write_recording

    if args.frames < 1:
        raise InputError(f"--frames must be >= 1, got {args.frames}")
    doc = write_recording(
        args.out,
        frames=args.frames,
        seed=args.seed,
        distances_m=tuple(args.distance),
        n_fruits=args.fruits,
        n_leaves=args.leaves,
        species=args.species,
        cultivars=tuple(args.cultivars),
        sensor=None if args.ideal else "azure_kinect",
        lighting=args.lighting,
    )
    print(
        f"wrote {len(doc['frames'])} captures to {args.out}/recording.mkv and the truth to "
        f"{args.out}/truth.json; try: pomona rgbd {args.out}/recording.mkv --out RUN && "
        f"pomona evaluate RUN --truth {args.out}/truth.json"
    )
    return 0


def run_views(args) -> int:
    from pomona.synth.views import ViewsSpec, write_views_dataset

    spec = ViewsSpec(
        frames=args.frames,
        seed=args.seed,
        radius_m=args.radius,
        arc_deg=args.arc,
        n_fruits=args.fruits,
        n_leaves=args.leaves,
        n_markers=args.markers,
        marker_size_m=args.marker_size,
        lighting=args.lighting,
        resolution=args.resolution,
    )
    doc = write_views_dataset(args.out, spec)
    print(f"wrote {len(doc['frames'])} views with {len(doc['markers'])} markers to {args.out}")
    return 0


def run_video(args) -> int:
    import sys

    from pomona.synth.video import VideoSpec, write_video_dataset

    spec = VideoSpec(
        seconds=args.seconds,
        fps=args.fps,
        seed=args.seed,
        resolution=args.resolution,
        hfov_deg=args.hfov,
        radius_m=args.radius,
        arc_deg=args.arc,
        wobble_m=args.wobble,
        roll_deg=args.roll,
        blur_share=args.blur_share,
        jerk_deg_s=args.jerk,
        exposure_s=args.exposure,
        n_fruits=args.fruits,
        n_leaves=args.leaves,
        n_markers=0 if args.no_markers else args.markers,
        marker_size_m=args.marker_size,
        plain_share=args.plain_share,
        ball_diameter_m=None if args.ball_mm is None else args.ball_mm / 1000,
        ball_color=args.ball_color,
        cultivars=tuple(args.cultivars),
        lighting=args.lighting,
        save_frames=not args.no_frames,
    )
    bar = None
    if not args.quiet:
        from tqdm import tqdm

        bar = tqdm(total=spec.n_frames, unit="frame", desc="video", file=sys.stderr)

    def progress(done: int, total: int, name: str) -> None:
        if bar is not None:
            bar.update(done - bar.n)

    try:
        doc = write_video_dataset(args.out, spec, progress=progress)
    finally:
        if bar is not None:
            bar.close()
    n_blur = sum(f["blurred"] for f in doc["frames"])
    n_plain = sum(not f["textured"] for f in doc["fruits"])
    print(
        f"wrote {len(doc['frames'])} frames ({spec.seconds:g} s at {spec.fps:g} fps, {n_blur} "
        f"motion-blurred) of {len(doc['fruits'])} fruits ({n_plain} untextured) and "
        f"{len(doc['markers'])} markers{' and a reference ball' if doc['ball'] else ''} to "
        f"{args.out}/video.mp4, with truth.json"
    )
    return 0


def _add_orchard(sub) -> None:
    o = sub.add_parser(
        "orchard", help="many trees' RGB-D sequences and their manifest, for pomona batch"
    )
    o.add_argument("--trees", type=int, default=3, help="number of trees (default 3)")
    o.add_argument("--out", required=True, help="output directory (manifest.csv, trees/)")
    o.add_argument("--frames", type=int, default=2, help="frames per tree (default 2)")
    o.add_argument(
        "--resolution", type=_resolution, default=(256, 212), help="frame WxH (default 256x212)"
    )
    o.add_argument("--fruits", type=int, default=10, help="fruits per tree (default 10)")
    o.add_argument("--leaves", type=int, default=150, help="leaves per tree (default 150)")
    o.add_argument("--seed", type=int, default=0, help="seed; tree i uses seed + i")
    o.add_argument(
        "--dates", nargs="+", default=(), help="record every tree on these dates (YYYY-MM-DD)"
    )
    o.add_argument(
        "--growth",
        type=float,
        nargs="+",
        default=(),
        help="the fruits' size on each date relative to the last (e.g. 0.8 0.9 1)",
    )
    o.set_defaults(func=run_orchard)


def run_orchard(args) -> int:
    import sys

    from pomona.synth.orchard import OrchardSpec, write_orchard

    spec = OrchardSpec(
        trees=args.trees,
        frames=args.frames,
        resolution=tuple(args.resolution),
        n_fruits=args.fruits,
        n_leaves=args.leaves,
        seed=args.seed,
        dates=tuple(args.dates),
        growth=tuple(args.growth),
    )
    from tqdm import tqdm

    with tqdm(total=spec.trees * max(1, len(spec.dates)), unit="tree", file=sys.stderr) as bar:
        manifest = write_orchard(args.out, spec, progress=lambda d, t, n: bar.update(d - bar.n))
    print(f"wrote {spec.trees} trees and {manifest}; try: pomona batch {manifest} --out RUN")
    return 0
