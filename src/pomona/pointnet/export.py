"""A trained PointNet as an ONNX file (torch and onnx needed here; onnxruntime runs the result).

The export takes the network's four inputs (``points`` (B, N, 3), ``uv`` (B, N, 2), ``image``
(B, 4, S, S), ``range`` (B, 1); B dynamic, N the model's ``n_points``) and gives ``prob`` (B, N)
(the fruit probability of each point), ``center`` and ``size`` (B, 3) (normalised, centre
view). The architecture's settings and the box centre's validation error go in the file's
metadata (``pomona.*``).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from pomona.errors import InputError, require
from pomona.io.onnx_files import export_with_metadata

__all__ = ["ONNX_FORMAT", "export_onnx"]

ONNX_FORMAT = "pomona-pointnet-onnx"
INPUTS = ("points", "uv", "image", "range")
OUTPUTS = ("prob", "center", "size")


def _wrapped(model):
    """The model with a probability, not a logit, per point, and no stage-1 centre."""
    torch = require("torch", "train", what="exporting a PointNet")

    class Exported(torch.nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.net = model

        def forward(self, points, uv, image, rng):
            logits, _c1, center, size = self.net(points, uv, image, rng)
            return torch.sigmoid(logits), center, size

    return Exported().eval()


def export_onnx(
    weights: str | Path,
    out: str | Path,
    *,
    n_points: int | None = None,
    opset: int = 17,
    checkpoint: dict | None = None,
) -> Path:
    """Write a ``pointnet.pt`` as an ONNX file (atomically); returns ``out``.

    Args:
        n_points: the points per input the export is for: the model's own (the default); any
            other is an InputError (a PointNet is trained for its number of points).
        checkpoint: ``weights``' contents already read (``torch.load``), not read again.
    """
    torch = require("torch", "train", what="exporting a PointNet to ONNX")
    require("onnx", "train", what="exporting a PointNet to ONNX")  # before the checkpoint loads
    from pomona.pointnet.train import load_checkpoint

    model, cfg, ckpt = load_checkpoint(weights, checkpoint)
    if n_points is not None and int(n_points) != cfg.n_points:
        raise InputError(
            f"{weights} was trained for {cfg.n_points} points per cluster, not {n_points}: "
            f"export it with --points {cfg.n_points} (or train a model for {n_points})"
        )
    gen = torch.Generator().manual_seed(0)
    n, s = cfg.n_points, cfg.crop_px
    args = (
        torch.rand((2, n, 3), generator=gen),
        torch.rand((2, n, 2), generator=gen) * 2 - 1,
        torch.rand((2, 4, s, s), generator=gen) - 0.5,
        torch.ones((2, 1)),
    )
    val = ckpt.get("val", {})
    meta = {
        "format": ONNX_FORMAT,
        "config": json.dumps(cfg.to_dict()),
        "center_rms_m": json.dumps(list(val.get("center_rms_m", [np.nan] * 3))),
        "iteration": str(int(ckpt.get("iteration", 0))),
    }
    return export_with_metadata(
        _wrapped(model),
        args,
        out,
        metadata=meta,
        input_names=INPUTS,
        output_names=OUTPUTS,
        dynamic_axes={k: {0: "batch"} for k in (*INPUTS, *OUTPUTS)},
        opset=opset,
        what="exporting a PointNet to ONNX",
    )
