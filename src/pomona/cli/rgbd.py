"""``pomona rgbd``: the RGB-D road over a sequence folder or one colour + depth frame."""

from __future__ import annotations

import argparse
import dataclasses
import sys
from typing import TYPE_CHECKING

from pomona.camera import PRESETS

if TYPE_CHECKING:
    from pomona.rgbd.sizing_config import SizingConfig

#: ``--sizing``'s choices: ``auto`` and :data:`pomona.rgbd.sizing_config.SIZING_PROFILES`,
#: spelled here so that parsing the command line does not load the road.
SIZING_CHOICES = ("auto", "ideal", "field")


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "rgbd",
        help="find, locate and size fruits in RGB-D frames",
        description=(
            "Find, locate and size the fruits in colour + registered depth frames. Give a sequence "
            "folder (color/, depth/, intrinsics.json in Open3D's layout), a RealSense recording "
            "(.bag/.db3; needs pip install 'pomona[realsense]'), an Azure Kinect recording "
            "(k4arecorder's .mkv) or one frame with --color, "
            "--depth and --intrinsics. Writes OUT/fruits.json, OUT/fruits.csv, overlays, clouds "
            "and OUT/report.html; a rerun skips frames already done."
        ),
    )
    _input_options(p)
    _road_options(p)
    _run_options(p)
    p.set_defaults(func=run)


def _input_options(p) -> None:
    """The frames: a sequence folder or one frame, and how to read them."""
    p.add_argument(
        "seq",
        nargs="?",
        help="RGB-D sequence folder, or a recording: RealSense (.bag/.db3: depth aligned to "
        "colour by the SDK) or Azure Kinect (.mkv: colour undistorted, depth registered to it "
        "with the device's calibration); a recording's frames are extracted into "
        "OUT/recording/ first",
    )
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--color", help="one colour image (PNG/JPEG)")
    p.add_argument("--depth", help="its registered depth (16-bit PNG/TIFF or NPY)")
    p.add_argument(
        "--intrinsics",
        help=f"intrinsics JSON (Open3D layout) or a preset: {', '.join(sorted(PRESETS))}",
    )
    p.add_argument(
        "--depth-scale",
        type=float,
        default=None,
        help="depth units per metre (default: intrinsics.json's depth_scale, else 1000)",
    )


def _road_options(p) -> None:
    """The road's options: the 2D segmenter, the sizes admitted, the clustering."""
    p.add_argument(
        "--segmenter",
        default="color",
        help="2D segmenter: color (default), maskrcnn (a model from 'pomona train', --weights) "
        "or color+maskrcnn (the colour instances and the network's that overlap none of them)",
    )
    p.add_argument(
        "--weights",
        default=None,
        help="the maskrcnn segmenter's model: model.pt (torch) or an export from 'pomona "
        "export' (.onnx, runs on onnxruntime)",
    )
    p.add_argument(
        "--min-score",
        type=float,
        default=None,
        help="least detection score of the Mask R-CNN's instances (default 0.5); a model trained "
        "on few images may do better higher (benchmarks/RESULTS.md)",
    )
    p.add_argument(
        "--pointnet",
        default=None,
        metavar="MODEL",
        help="the learned 3D stage: a PointNet from 'pomona train pointnet' (pointnet.pt, torch) "
        "or its export (.onnx, onnxruntime), run on each fruit's points between the OPTICS "
        "split and the sizing (default: the geometric stages alone)",
    )
    p.add_argument(
        "--fruit-color",
        choices=["auto", "red", "yellow"],
        default=None,
        help="which fruit colour the colour segmenter looks for (default: its own, auto)",
    )
    p.add_argument(
        "--diameter-range-mm",
        nargs=2,
        type=float,
        metavar=("MIN", "MAX"),
        default=(30.0, 140.0),
        help="admissible fruit diameters (30 140)",
    )
    p.add_argument(
        "--sizing",
        choices=SIZING_CHOICES,
        default="auto",
        help="the sizing profile: auto (default) is ideal for pomona's simulated ideal-sensor "
        "frames (a truth.json of 'pomona synth' beside them) and field for any other; ideal for "
        "masks that follow the fruit's colour edge and fruit hanging stem up, as on the "
        "simulator's renders; field for a real sensor's frames: the mask's edge searched on "
        "both sides for the colour edge, the outline's rim by consensus (leaf bits, missed "
        "shaded sides left out), the diameter as the outline's "
        "largest width (fruit at any angle) with the doubt between a tall and a flat fruit in "
        "its uncertainty, and a track's views taken as sharing more of their errors (its fused "
        "uncertainty wider); see README",
    )
    p.add_argument(
        "--mask-edge-px",
        type=float,
        default=None,
        metavar="PX",
        help="how far the masks' edges may lie off the fruit's limb, pixels, stated in every "
        "size's uncertainty (the profile's: 1.5 ideal, 0.8 field; 0 for exact masks)",
    )
    p.add_argument(
        "--cluster",
        choices=["always", "auto", "never"],
        default="auto",
        help="manifold OPTICS only on the frustums that may hold several objects (auto, "
        "default), on every frustum (always, as the paper), or never",
    )
    p.add_argument(
        "--no-cluster", action="store_true", help="skip manifold OPTICS (same as --cluster never)"
    )


def _run_options(p) -> None:
    """Raw frames and recordings, and the run itself (rerun, seed, jobs, tracking, quiet)."""
    p.add_argument(
        "--rig",
        default=None,
        help="a rig calibration JSON (both cameras' matrices and OpenCV distortion, the depth "
        "camera's pose; see pomona.io.rig) or a Kinect v2's iai_kinect2 calibration folder "
        "(calib_color.yaml, calib_ir.yaml, calib_pose.yaml, calib_depth.yaml): SEQ then holds "
        "raw colour and depth, each in its own camera's geometry, registered into "
        "OUT/recording/ first",
    )
    p.add_argument(
        "--every",
        type=int,
        default=1,
        help="of a recording, every N-th frame (1: all)",
    )
    p.add_argument("--max-frames", type=int, default=None, help="of a recording, at most N frames")
    p.add_argument("--redo", action="store_true", help="process frames already done again")
    p.add_argument("--seed", type=int, default=0, help="seed of the random parts (0)")
    p.add_argument(
        "--jobs",
        type=int,
        default=1,
        help="frames processed at once, each in a process of its own (default 1); the results "
        "are the same as with 1",
    )
    p.add_argument(
        "--no-track",
        action="store_true",
        help="size every frame's fruits from that frame alone (default: a fruit seen in several "
        "frames of a sequence is found again by registering the frames on their fruits, and "
        "its size and centre are fused over them)",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def build_config(args: argparse.Namespace, profile: str | None = None):
    """The road's settings from the command line; ``profile``: the sizing profile already
    resolved (:func:`chosen_profile`), else resolved here."""
    from pomona.errors import InputError
    from pomona.pipelines.rgbd import RGBDConfig
    from pomona.rgbd.separate import SeparateConfig

    lo, hi = args.diameter_range_mm
    if not 0 < lo < hi:
        raise InputError(f"--diameter-range-mm needs 0 < MIN < MAX, got {lo} {hi}")
    if args.mask_edge_px is not None and not 0 <= args.mask_edge_px <= 20:
        raise InputError(f"--mask-edge-px needs 0 <= PX <= 20, got {args.mask_edge_px}")
    seg_opts = {}
    learned = args.segmenter in ("maskrcnn", "color+maskrcnn")
    if learned:
        if not args.weights:
            raise InputError(
                f"--segmenter {args.segmenter} needs --weights MODEL.pt (from 'pomona train') "
                "or MODEL.onnx (from 'pomona export')"
            )
        seg_opts["weights"] = str(args.weights)
        if args.min_score is not None:
            seg_opts["score_threshold"] = args.min_score
    elif args.weights or args.min_score is not None:
        raise InputError("--weights and --min-score are for --segmenter maskrcnn or color+maskrcnn")
    if args.fruit_color:
        if args.segmenter == "maskrcnn":
            raise InputError("--fruit-color is an option of the color segmenter")
        seg_opts["fruit_color"] = args.fruit_color
    return RGBDConfig(
        segmenter=args.segmenter,
        segmenter_options=seg_opts,
        separate=SeparateConfig(
            cluster={"always": True, "auto": "auto", "never": False}[
                "never" if args.no_cluster else args.cluster
            ]
        ),
        sizing=sizing_options(
            profile or chosen_profile(args), (lo / 1000, hi / 1000), args.mask_edge_px
        ),
        pointnet=_pointnet(args.pointnet),
    )


def chosen_profile(args: argparse.Namespace) -> str:
    """The sizing (and tracking) profile of the run: ``--sizing``, with ``auto`` resolved on
    the input (:func:`pomona.io.provenance.sizing_profile_for`; raw frames registered with
    ``--rig`` are a real rig's)."""
    from pomona.io.provenance import sizing_profile_for

    source = args.seq or args.color
    return sizing_profile_for(args.sizing, [] if args.rig or not source else [source])


def sizing_options(
    profile: str, range_m: tuple[float, float], mask_edge_px: float | None
) -> SizingConfig:
    """The sizing stage's settings: the profile ``profile`` (``ideal`` or ``field``) with the
    admissible diameters ``range_m`` (metres) and, when given, the stated mask edge (pixels)."""
    from pomona.rgbd.sizing_config import SizingConfig, sizing_profile
    from pomona.rgbd.sphere import SizePrior

    cfg = sizing_profile(profile, SizingConfig(prior=SizePrior(*range_m)))
    if mask_edge_px is not None:
        cfg = dataclasses.replace(cfg, mask_edge_px=float(mask_edge_px))
    return cfg


def _pointnet(path: str | None) -> str | None:
    """The --pointnet model's path, opened once here so that a bad file fails before any frame."""
    if path is None:
        return None
    from pomona.pointnet.runtime import open_model

    open_model(path)
    return str(path)


def frames_from_args(args: argparse.Namespace):
    """(frames, label) from a sequence folder or --color/--depth/--intrinsics.

    The depth scale is ``--depth-scale``, else the ``depth_scale`` of an ``--intrinsics`` file,
    else the sequence's ``intrinsics.json``, else 1000 (millimetres). One frame is read (and
    checked) here, so a bad file is an error rather than a skipped frame.
    """
    from pomona.camera import load_intrinsics_and_scale
    from pomona.errors import InputError
    from pomona.io.rgbd import DEFAULT_DEPTH_SCALE, check_depth_scale, read_rgbd_frame
    from pomona.io.sources import open_rgbd_source, recording_extractor

    single = args.color or args.depth
    if args.seq and single:
        raise InputError("give a sequence folder or --color/--depth, not both")
    if not args.seq and not (args.color and args.depth and args.intrinsics):
        raise InputError(
            "give a sequence folder, or all of --color FILE --depth FILE --intrinsics FILE|PRESET"
        )
    if args.rig:
        if not args.seq or args.intrinsics or args.every != 1 or args.max_frames is not None:
            raise InputError(
                "--rig registers a folder of raw frames (SEQ/color, SEQ/depth): give SEQ, and "
                "no --intrinsics, --every or --max-frames"
            )
        from pomona.io.rig import read_rig, register_folder

        rig = read_rig(args.rig)
        if args.depth_scale is not None:
            rig = dataclasses.replace(rig, depth_scale=check_depth_scale(args.depth_scale))

        def register(path, out, *, every, max_frames, progress):
            return register_folder(path, rig, out, progress=progress)

        return _extract(args, register), str(args.seq)
    extract = recording_extractor(args.seq) if args.seq else None
    if extract is not None:
        if args.intrinsics or args.depth_scale is not None:
            raise InputError(
                "a recording holds its own intrinsics and depth units: drop --intrinsics "
                "and --depth-scale"
            )
        return _extract(args, extract), str(args.seq)
    if args.every != 1 or args.max_frames is not None:
        raise InputError("--every and --max-frames are for recordings (.bag/.db3/.mkv)")
    if args.depth_scale is not None:
        check_depth_scale(args.depth_scale, "--depth-scale")
    if args.seq:
        seq, _ = open_rgbd_source(
            args.seq, args.out, intrinsics=args.intrinsics, depth_scale=args.depth_scale
        )
        return seq, str(args.seq)
    intr, file_scale = load_intrinsics_and_scale(args.intrinsics)
    scale = args.depth_scale if args.depth_scale is not None else file_scale
    frame = read_rgbd_frame(
        args.color, args.depth, intr, DEFAULT_DEPTH_SCALE if scale is None else scale
    )
    return [frame], str(args.color)


def _extract(args: argparse.Namespace, extract_recording) -> list:
    """The frames of a recording, extracted into OUT/recording/ (resumable) by
    ``extract_recording`` (:mod:`pomona.io.realsense`'s or :mod:`pomona.io.azure`'s)."""
    from pathlib import Path

    from pomona.io.sources import recording_frames

    bar = None
    if not args.quiet:
        from tqdm import tqdm

        bar = tqdm(unit="frame", desc="extract", file=sys.stderr)

    def progress(done: int, total: int, _name: str) -> None:
        if bar is not None:
            bar.total = total or None  # 0: the recording does not say
            bar.update(done - bar.n)

    try:
        frames, rec = recording_frames(
            extract_recording,
            args.seq,
            Path(args.out) / "recording",
            every=args.every,
            max_frames=args.max_frames,
            progress=progress,
        )
    finally:
        if bar is not None:
            bar.close()
    print(
        f"{len(rec.names)} frame(s) of {args.seq} in {rec.root} ({rec.written} extracted, "
        f"{rec.reused} already there)",
        file=sys.stderr,
    )
    return frames


def _print_warnings(warnings) -> None:
    """Each plausibility warning once, with the frames that gave it (by check and message)."""
    by: dict[tuple[str, str], list[str]] = {}
    for frame, w in warnings:
        by.setdefault((w["check"], w["message"]), []).append(frame)
    for (_check, message), frames in by.items():
        where = frames[0] if len(frames) == 1 else f"{len(frames)} frames, e.g. {frames[0]}"
        print(f"warning ({where}): {message}", file=sys.stderr)


def run(args: argparse.Namespace) -> int:
    from pomona.cli import opencv_single_thread
    from pomona.errors import InputError
    from pomona.pipelines.sequence import run_sequence
    from pomona.rgbd.track import track_profile

    opencv_single_thread()
    profile = chosen_profile(args)
    config = build_config(args, profile)
    frames, label = frames_from_args(args)
    if args.sizing == "auto" and not args.quiet:
        what = "" if profile == "ideal" else "not "
        print(
            f"sizing profile: {profile} (the frames are {what}pomona's simulated ideal-sensor "
            "ones; --sizing ideal|field to choose)",
            file=sys.stderr,
        )
    bar = None
    if not args.quiet:
        from tqdm import tqdm

        bar = tqdm(total=len(frames), unit="frame", desc="rgbd", file=sys.stderr)

    def progress(done: int, total: int, name: str) -> None:
        if bar is not None:
            bar.set_postfix_str(name)
            bar.update(1)

    try:
        summary = run_sequence(
            frames,
            args.out,
            config=config,
            redo=args.redo,
            progress=progress,
            rng_seed=args.seed,
            jobs=args.jobs,
            title=f"pomona: fruits in {label}",
            track=False if args.no_track else track_profile(profile),
        )
    finally:
        if bar is not None:
            bar.close()
    for name, err in summary.failed:
        print(f"frame {name} skipped: {err}", file=sys.stderr)
    n_ok = len(summary.done) + len(summary.reused)
    if n_ok == 0:
        name, err = summary.failed[0] if summary.failed else ("-", "no frames")
        raise InputError(
            f"none of the {len(frames)} frame(s) could be processed (first, {name}: {err})"
        )
    print(
        f"{len(summary.records)} fruits in {n_ok} frame(s) ({len(summary.done)} done, "
        f"{len(summary.reused)} reused from an earlier run, {len(summary.failed)} skipped); "
        f"results in {args.out}/fruits.json, report in {args.out}/report.html"
    )
    _print_warnings(summary.warnings)
    if summary.no_depth:
        out_of_range = any(w["check"] == "depth_out_of_range" for _f, w in summary.warnings)
        why = (
            "depth outside the road's depth range, see the warnings above"
            if out_of_range
            else "outside the depth camera's field of view, or in depth holes"
        )
        print(
            f"{summary.no_depth} fruit-coloured region(s) had no depth to locate them ({why}) "
            "and were not measured"
        )
    sized = summary.records
    if summary.n_tracks is not None and n_ok > 1:
        print(
            f"{summary.n_tracks} distinct fruits: each seen in one or more frames, sized over them"
        )
        from pomona.records import one_per_fruit

        sized = one_per_fruit(summary.records)
    if sized and not args.quiet:
        from pomona.grading import grade

        bands = grade([r.diameter * 1000 for r in sized])
        print("EU size bands (mm): " + ", ".join(f"{b} {n}" for b, n in bands.items() if n))
    return 0
