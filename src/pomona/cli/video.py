"""``pomona video``: the video road over a phone video or an image folder of one tree."""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "video",
        help="count, locate and size every fruit of a tree from a phone video",
        description=(
            "Apple3D's road on a CPU: keyframes of a video (or an image folder), fruit masks, "
            "structure from motion (pycolmap), metric scale from ArUco markers, every fruit "
            "joined across the keyframes and sized from its outlines. Writes OUT/fruits.json, "
            "OUT/fruits.csv, OUT/cameras.json, OUT/scale.json, clouds, overlays and "
            "OUT/report.html; a rerun reuses keyframes, masks and the SfM model whose inputs "
            "are unchanged."
        ),
    )
    p.add_argument("source", help="a video file (.mp4, .mov, ...) or a folder of JPEG/PNG images")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument(
        "--marker-size-mm",
        type=float,
        default=None,
        help="side of the ArUco markers' black square in mm; without it results stay in model "
        "units (no metric sizes)",
    )
    p.add_argument("--marker-dict", default="DICT_4X4_50", help="ArUco dictionary (DICT_4X4_50)")
    p.add_argument(
        "--ball-mm",
        type=float,
        default=None,
        help="diameter in mm of a reference ball in the canopy (a colour no fruit has, see "
        "--ball-color): the metric scale from its outlines (with markers: both, weighted)",
    )
    p.add_argument(
        "--ball-color",
        default="magenta",
        help="the reference ball's colour: magenta (default), purple or blue",
    )
    p.add_argument(
        "--intrinsics",
        default=None,
        help="camera intrinsics JSON (Open3D layout) for the frames' size; default: EXIF, else "
        "self-calibrated by SfM",
    )
    p.add_argument("--segmenter", default="color", help="2D segmenter: color (default) or maskrcnn")
    p.add_argument("--weights", default=None, help="the maskrcnn segmenter's model (.pt or .onnx)")
    p.add_argument(
        "--masks",
        default=None,
        metavar="DIR",
        help="fruit instance maps made elsewhere instead of a segmenter: DIR/NAME.png per frame "
        "(16-bit ids, 0 = no fruit)",
    )
    p.add_argument(
        "--min-score",
        type=float,
        default=None,
        help="least instance score kept (default: the segmenter's own; Mask R-CNN 0.5)",
    )
    p.add_argument(
        "--every",
        type=int,
        default=None,
        metavar="N",
        help="every N-th frame instead of Apple3D's keyframe rule (the simple baseline)",
    )
    p.add_argument(
        "--dense",
        action="store_true",
        help="also match the fruit masks densely (OpenCV SGBM); the points refine the counted "
        "fruits' sizes where they agree with the outlines (slower; the count is the same)",
    )
    p.add_argument(
        "--snap-edges",
        choices=["auto", "on", "off"],
        default="auto",
        help="move the masks' free outlines onto the keyframes' colour edges (within 2 px) "
        "before the counted fruits are sized (auto: on for a segmenter, off for --masks)",
    )
    p.add_argument(
        "--working-px",
        type=int,
        default=0,
        metavar="N",
        help="a segmenter's masks made, joined and sized on keyframes resized to this shorter "
        "side when theirs is longer (360: the 640x360 the settings were chosen at; "
        "default 0: the full frames; --masks maps are always used at full size)",
    )
    p.add_argument(
        "--matcher",
        choices=["auto", "sequential", "exhaustive"],
        default="auto",
        help="SfM feature matching (auto: exhaustive up to 40 keyframes, sequential above)",
    )
    p.add_argument(
        "--diameter-range-mm",
        nargs=2,
        type=float,
        metavar=("MIN", "MAX"),
        default=(30.0, 140.0),
        help="admissible fruit diameters (30 140): others are dropped and counted",
    )
    p.add_argument("--seed", type=int, default=0, help="seed of the segmenter's random parts")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=run)


def config_from_args(args: argparse.Namespace):
    """The :class:`~pomona.pipelines.video.VideoConfig` the flags ask for."""
    from pomona.errors import InputError
    from pomona.pipelines.video import VideoConfig
    from pomona.video.ball import BallConfig
    from pomona.video.dense import DenseConfig
    from pomona.video.scale import ScaleConfig
    from pomona.video.sfm import SfmConfig

    if args.marker_size_mm is not None and not args.marker_size_mm > 0:
        raise InputError(f"--marker-size-mm must be positive, got {args.marker_size_mm}")
    side = None if args.marker_size_mm is None else args.marker_size_mm / 1000
    if args.working_px < 0 or 0 < args.working_px < 16:
        raise InputError(f"--working-px must be 0 (full frames) or >= 16, got {args.working_px}")
    if args.ball_mm is not None and not args.ball_mm > 0:
        raise InputError(f"--ball-mm must be positive, got {args.ball_mm}")
    if args.segmenter == "maskrcnn" and args.masks is None and not args.weights:
        raise InputError("--segmenter maskrcnn needs --weights MODEL (.pt or .onnx)")
    if args.weights and not Path(args.weights).is_file():
        raise InputError(f"--weights {args.weights}: no such file")
    ball = BallConfig(
        diameter_m=None if args.ball_mm is None else args.ball_mm / 1000, color=args.ball_color
    )
    return VideoConfig(
        every_nth=args.every,
        segmenter=args.segmenter,
        weights=args.weights,
        masks_dir=args.masks,
        min_score=args.min_score,
        sfm=dataclasses.replace(SfmConfig(), matcher=args.matcher),
        scale=ScaleConfig(marker_side_m=side, dictionary=args.marker_dict),
        ball=ball,
        dense=DenseConfig() if args.dense else None,
        snap_edges={"auto": None, "on": True, "off": False}[args.snap_edges],
        diameter_range_mm=tuple(args.diameter_range_mm),
        working_short_px=args.working_px or None,
        seed=args.seed,
    )


class _Bars:
    """One tqdm bar per stage, on stderr."""

    def __init__(self, quiet: bool) -> None:
        self.quiet, self.bars = quiet, {}

    def __call__(self, stage: str, done: int, total: int | None) -> None:
        if self.quiet:
            return
        from tqdm import tqdm

        bar = self.bars.get(stage)
        if bar is None:
            for other in self.bars.values():
                other.close()
            bar = self.bars[stage] = tqdm(total=total, desc=stage, file=sys.stderr, leave=False)
        bar.total = total
        bar.n = done
        bar.refresh()

    def close(self) -> None:
        for bar in self.bars.values():
            bar.close()


def run(args: argparse.Namespace) -> int:
    from pomona.errors import InputError
    from pomona.io.video_outputs import write_video_outputs
    from pomona.pipelines.video import run_video

    src, out = Path(args.source), Path(args.out)
    if out.exists() and not out.is_dir():
        raise InputError(f"--out {out} exists and is not a folder")
    cfg = config_from_args(args)
    bars = _Bars(args.quiet)
    try:
        result = run_video(src, out, cfg, args.intrinsics, progress=bars)
    finally:
        bars.close()
    options = {"source": str(src), "intrinsics": args.intrinsics, "config": dataclasses.asdict(cfg)}
    paths = write_video_outputs(
        out, result, options=options, frame_names=src.is_file(), title=f"pomona video: {src.name}"
    )
    sc = result.scale
    if sc.warning:
        print(f"warning: {sc.warning}", file=sys.stderr)
    unit = "mm" if sc.world_from_model is not None else "model units"
    kf = result.keyframes
    print(
        f"{len(result.records)} fruits counted and sized ({unit}); {result.unsized} more seen in "
        f"2+ keyframes but not sized, {result.single_view} in one keyframe only; "
        f"{result.reconstruction.n_registered} of {len(kf.names)} keyframes "
        f"registered ({kf.n_frames} frames); reused: {', '.join(result.reused) or 'nothing'}"
    )
    print(f"wrote {paths['json']}, {paths['csv']} and {paths['report']}")
    return 0
