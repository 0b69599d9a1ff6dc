"""``pomona train [maskrcnn|pointnet] DATA...``: train the RGB-D Mask R-CNN segmenter (the
default) or the learned 3D stage's PointNet on labelled images."""

from __future__ import annotations

import argparse
import sys


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "train",
        help="train the RGB-D Mask R-CNN segmenter or the 3D stage's PointNet on labelled images",
        description=(
            "'pomona train [maskrcnn] DATA...': train the RGB-D feature-fusion Mask R-CNN (depth "
            "as a jet colormap) on labelled "
            "images: pomona RGB-D sequence folders with instances/ (as 'pomona synth rgbd' "
            "writes), video folders with frames/ and instances/ (as 'pomona synth video' "
            "writes; colour only, so with --no-depth) and/or COCO instance .json files (images "
            "beside them, depth optional in depth/). Writes OUT/model.pt (atomically, every "
            "--checkpoint-every iterations); --resume goes on from it. Use it with 'pomona rgbd "
            "--segmenter maskrcnn --weights OUT/model.pt' (or 'pomona video ...'). 'pomona train pointnet DATA...': train the learned 3D stage "
            "(F-PointNet; --variant improved: after the OPTICS split, with PointFusion image "
            "features) on the same data (COCO frames need depth/ and their camera), validating "
            "as it goes; writes OUT/pointnet.pt; use it with 'pomona rgbd --pointnet "
            "OUT/pointnet.pt', or export it to ONNX to run without torch. Needs torch and "
            "torchvision (pip install 'pomona[train]')."
        ),
    )
    p.add_argument(
        "data",
        nargs="+",
        help="'maskrcnn' (the default) or 'pointnet', then sequence or video folders and/or COCO "
        ".json files",
    )
    p.add_argument("--out", required=True, help="output folder (model.pt or pointnet.pt)")
    p.add_argument(
        "--iterations", type=int, default=None, help="optimiser steps (2000; pointnet 3000)"
    )
    p.add_argument(
        "--batch", type=int, default=None, help="images (pointnet: clusters) per step (2; 32)"
    )
    p.add_argument("--lr", type=float, default=None, help="learning rate (0.01; pointnet 0.001)")
    p.add_argument(
        "--points", type=int, default=512, help="pointnet: points per cluster input (512)"
    )
    p.add_argument(
        "--variant",
        choices=["improved", "classic"],
        default="improved",
        help="pointnet: improved (OPTICS clusters + image features) or classic F-PointNet",
    )
    p.add_argument(
        "--intrinsics", default=None, help="pointnet: the camera of COCO frames (JSON or preset)"
    )
    p.add_argument("--crop", type=int, default=320, help="training crop side, pixels (320)")
    p.add_argument(
        "--backbone",
        choices=["resnet18", "resnet34", "resnet50"],
        default="resnet50",
        help="each trunk's ResNet (resnet50)",
    )
    p.add_argument("--no-depth", action="store_true", help="colour only (a plain Mask R-CNN)")
    p.add_argument(
        "--small-heads",
        action="store_true",
        help="a 128-channel pyramid and narrower heads: 2.7x faster a step on a CPU",
    )
    p.add_argument(
        "--pretrained",
        action="store_true",
        help="start the trunks from torchvision's ImageNet weights (downloads them once)",
    )
    p.add_argument("--depth-scale", type=float, default=None, help="depth units per metre")
    p.add_argument("--category", default=None, help="COCO category to learn (default: all)")
    p.add_argument("--checkpoint-every", type=int, default=100, help="steps between saves (100)")
    p.add_argument("--resume", action="store_true", help="go on from OUT/model.pt (pointnet.pt)")
    p.add_argument("--seed", type=int, default=0, help="seed (0)")
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


_KINDS = ("maskrcnn", "pointnet")


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from pomona.errors import InputError, require

    kind = "maskrcnn"
    if args.data[0] in _KINDS and not Path(args.data[0]).exists():
        kind, args.data = args.data[0], args.data[1:]
    if not args.data:
        raise InputError(f"pomona train {kind}: give the training data (folders, .json files)")
    if kind == "pointnet":
        return run_pointnet(args)
    args.iterations = 2000 if args.iterations is None else args.iterations
    args.batch = 2 if args.batch is None else args.batch
    args.lr = 0.01 if args.lr is None else args.lr
    require("torch", "train", what="pomona train")
    require("torchvision", "train", what="pomona train")
    from pomona.segment2d.maskrcnn import SMALL_HEADS, MaskRCNNConfig
    from pomona.segment2d.train import TrainConfig, load_samples, train_maskrcnn

    samples = load_samples(args.data, depth_scale=args.depth_scale, category=args.category)
    model_cfg = MaskRCNNConfig(
        backbone=args.backbone,
        use_depth=not args.no_depth,
        **(SMALL_HEADS if args.small_heads else {}),
    )
    cfg = TrainConfig(
        iterations=args.iterations,
        batch=args.batch,
        lr=args.lr,
        crop=args.crop,
        checkpoint_every=args.checkpoint_every,
        seed=args.seed,
        weights_backbone="DEFAULT" if args.pretrained else None,
        threads=args.threads,
    )
    bar, progress = _bar(args, cfg.iterations, "train")
    try:
        path = train_maskrcnn(
            samples,
            args.out,
            model_config=model_cfg,
            config=cfg,
            resume=args.resume,
            progress=progress,
        )
    finally:
        if bar is not None:
            bar.close()
    print(f"trained on {len(samples)} labelled images; model in {path}")
    print(
        f"use it: pomona rgbd SEQ --segmenter maskrcnn --weights {path} --out RUN; without "
        f"torch: pomona export {path} --out {path.with_suffix('.onnx')} --size WIDTHxHEIGHT"
    )
    return 0


def _bar(args, total: int, desc: str):
    """A tqdm bar on stderr (None with --quiet) and the progress callback that shows the losses."""
    bar = None
    if not args.quiet:
        from tqdm import tqdm

        bar = tqdm(total=total, unit="it", desc=desc, file=sys.stderr)

    def progress(done: int, total: int, losses: dict) -> None:
        if bar is None:
            return
        bar.n = done
        shown = [f"{k} {losses[k]:.3f}" for k in ("loss", "seg", "corner") if k in losses]
        if "f1" in losses:
            shown += [f"val {losses['val_loss']:.3f}", f"F1 {losses['f1']:.3f}"]
        bar.set_postfix_str(", ".join(shown))
        bar.refresh()

    return bar, progress


def run_pointnet(args: argparse.Namespace) -> int:
    """``pomona train pointnet DATA... --out M``."""
    from pomona.camera import load_intrinsics
    from pomona.errors import require

    require("torch", "train", what="pomona train pointnet")
    from pomona.pointnet.config import PointNetConfig
    from pomona.pointnet.data import load_frames
    from pomona.pointnet.train import TrainConfig, train

    intr = load_intrinsics(args.intrinsics) if args.intrinsics else None
    frames = load_frames(
        args.data, intrinsics=intr, depth_scale=args.depth_scale, category=args.category
    )
    cfg = TrainConfig(
        iterations=3000 if args.iterations is None else args.iterations,
        batch=32 if args.batch is None else args.batch,
        lr=1e-3 if args.lr is None else args.lr,
        checkpoint_every=args.checkpoint_every,
        seed=args.seed,
        threads=args.threads,
    )
    model_cfg = PointNetConfig(variant=args.variant, n_points=args.points)
    bar, progress = _bar(args, cfg.iterations, f"train pointnet ({args.variant})")
    try:
        path = train(
            frames, args.out, model_config=model_cfg, config=cfg, resume=args.resume,
            progress=progress,
        )  # fmt: skip
    finally:
        if bar is not None:
            bar.close()
    print(f"trained on {len(frames)} labelled RGB-D frames; model in {path}")
    print(
        f"use it: pomona rgbd SEQ --pointnet {path} --out RUN; without torch: pomona export "
        f"{path} --out {path.with_suffix('.onnx')}, then --pointnet {path.with_suffix('.onnx')}"
    )
    return 0
