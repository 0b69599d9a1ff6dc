"""``pomona export``: a trained Mask R-CNN or PointNet as an ONNX file, to run without torch."""

from __future__ import annotations

import argparse
import re
from pathlib import Path


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "export",
        help="export a trained Mask R-CNN or PointNet to ONNX (inference on onnxruntime, no torch)",
        description=(
            "Export a 'pomona train' checkpoint as an ONNX file for one image size (the "
            "network sees images at their own scale): 'pomona rgbd --segmenter maskrcnn "
            "--weights MODEL.onnx' then runs it on onnxruntime (pip install 'pomona[infer]'), "
            "with the same instances as the checkpoint. A 'pomona train pointnet' model "
            "(M/pointnet.pt) exports without --size, for 'pomona rgbd --pointnet "
            "M/pointnet.onnx'. Exporting needs torch, torchvision and onnx (pip install "
            "'pomona[train]')."
        ),
    )
    p.add_argument(
        "weights", help="the checkpoint (OUT/model.pt or OUT/pointnet.pt of 'pomona train')"
    )
    p.add_argument("--out", required=True, help="the .onnx file to write")
    p.add_argument(
        "--size",
        default=None,
        help="Mask R-CNN: the frames' size WIDTHxHEIGHT in pixels, e.g. 512x424 (Kinect v2 depth)",
    )
    p.add_argument(
        "--points",
        type=int,
        default=None,
        help="PointNet: points per cluster (must be the model's; default: the model's)",
    )
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from pomona.errors import InputError, require
    from pomona.segment2d.maskrcnn_onnx import export_onnx

    out = Path(args.out)
    if out.suffix.lower() != ".onnx":
        raise InputError(f"--out must name a .onnx file (how pomona rgbd tells it), got {out}")
    torch = require("torch", "train", what="pomona export")
    from pomona.pointnet.export import export_onnx as export_pointnet
    from pomona.pointnet.train import CHECKPOINT_FORMAT as POINTNET_FORMAT

    ckpt = _read(torch, Path(args.weights))
    if isinstance(ckpt, dict) and ckpt.get("format") == POINTNET_FORMAT:
        path = export_pointnet(args.weights, out, n_points=args.points, checkpoint=ckpt)
        print(f"exported the PointNet {args.weights} to {path}")
        return 0
    if args.size is None:
        raise InputError("--size WIDTHxHEIGHT is needed to export a Mask R-CNN")
    m = re.fullmatch(r"\s*(\d+)\s*[xX]\s*(\d+)\s*", args.size)
    if not m:
        raise InputError(f"--size must be WIDTHxHEIGHT in pixels (e.g. 512x424), got {args.size!r}")
    width, height = int(m.group(1)), int(m.group(2))
    path = export_onnx(args.weights, out, height=height, width=width, checkpoint=ckpt)
    print(f"exported {args.weights} for {width}x{height} frames to {path}")
    return 0


def _read(torch, path: Path):
    """The checkpoint's contents, read once for both the choice of exporter and the export;
    None for a missing or unreadable file (the exporter reads it again and says why)."""
    if not path.is_file():
        return None
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception:  # a truncated or foreign file: torch raises many kinds
        return None
