"""The RGB-D Mask R-CNN without torch: export to ONNX, inference on onnxruntime.

A robot or a field laptop should not need a 5 GB deep-learning stack to run a trained model.
:func:`export_onnx` (``pomona export``; needs the ``train`` extra: torch, torchvision, onnx)
traces a :mod:`pomona.segment2d.train` checkpoint, whole (normalisation, proposals, boxes, masks
pasted into the image), for one image size, and stores the architecture's settings (depth range,
label) in the file's metadata. :class:`OnnxMaskRCNNSegmenter` runs that file with onnxruntime
(the ``infer`` extra) and gives the same instances as the torch segmenter on the same checkpoint.

An export is for the image size it was made for (the network sees images at their own scale,
and the trace fixes it): export once per sensor resolution.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np

from pomona.errors import InputError, require
from pomona.io.onnx_files import export_with_metadata, open_session, read_metadata
from pomona.segment2d.base import Instance, check_inputs
from pomona.segment2d.maskrcnn import (
    MaskRCNNConfig,
    check_thresholds,
    detections_to_instances,
    file_key,
    input_array,
    load_checkpoint,
    native_scale,
)

__all__ = ["ONNX_FORMAT", "OnnxMaskRCNNSegmenter", "export_onnx"]

ONNX_FORMAT = "pomona-maskrcnn-onnx"
_OUTPUTS = ("boxes", "labels", "scores", "masks")


def export_onnx(
    weights: str | Path,
    out: str | Path,
    *,
    height: int,
    width: int,
    opset: int = 17,
    checkpoint: dict | None = None,
) -> Path:
    """Write a checkpoint's model as an ONNX file for (height, width) images (atomically).

    Args:
        weights: a ``pomona train`` checkpoint (``model.pt``).
        out: the ``.onnx`` file to write.
        height, width: the image size (pixels) the export will take.
        opset: ONNX operator set.
        checkpoint: ``weights``' contents already read (``torch.load``), not read again.

    Returns:
        ``out``.
    """
    if not (isinstance(height, int | np.integer) and isinstance(width, int | np.integer)):
        raise InputError(f"export: image size must be whole pixels, got {height} x {width}")
    if not (32 <= height <= 8192 and 32 <= width <= 8192):
        raise InputError(f"export: image size {width}x{height} is outside 32-8192 pixels")
    torch = require("torch", "train", what="exporting to ONNX")
    require("onnx", "train", what="exporting to ONNX")  # before the checkpoint loads
    model, cfg, _ckpt = load_checkpoint(weights, checkpoint)
    native_scale(model, int(height), int(width))
    # A fixed, seeded image to trace with (what it shows does not matter).
    gen = torch.Generator().manual_seed(0)
    x = torch.rand((6 if cfg.use_depth else 3, int(height), int(width)), generator=gen)
    meta = {
        "format": ONNX_FORMAT,
        "config": json.dumps(dataclasses.asdict(cfg)),
        "height": str(int(height)),
        "width": str(int(width)),
    }
    return export_with_metadata(
        model,
        ([x],),
        out,
        metadata=meta,
        input_names=["image"],
        output_names=_OUTPUTS,
        dynamic_axes={k: {0: "detections"} for k in _OUTPUTS},
        opset=opset,
    )


_SESSIONS: dict[tuple, tuple] = {}


def _cached_session(path: Path, threads: int | None):
    """(session, config, (height, width)) of an export, made once per process while the file
    and the thread count are unchanged (a sequence makes one segmenter per frame, and a session
    takes about half a second to make)."""
    key = (*file_key(path), threads)
    if key not in _SESSIONS:
        session = open_session(path, threads)
        meta = read_metadata(session)
        if meta.get("format") != ONNX_FORMAT:
            raise InputError(f"{path} is not a pomona Mask R-CNN export (`pomona export`)")
        config = MaskRCNNConfig.from_dict(json.loads(meta["config"]))
        size = (int(meta["height"]), int(meta["width"]))
        _SESSIONS.clear()  # one model at a time
        _SESSIONS[key] = (session, config, size)
    return _SESSIONS[key]


class OnnxMaskRCNNSegmenter:
    """Fruit instances from an exported Mask R-CNN (:func:`export_onnx`) on onnxruntime
    (:class:`pomona.segment2d.Segmenter`).

    Args:
        weights: the ``.onnx`` file.
        score_threshold: least detection score kept.
        mask_threshold: mask probability above which a pixel is the fruit's.
        threads: onnxruntime's intra-op threads (None: its default).
    """

    complete_masks = False

    def __init__(
        self,
        weights: str | Path,
        *,
        score_threshold: float = 0.5,
        mask_threshold: float = 0.5,
        threads: int | None = None,
    ) -> None:
        check_thresholds(score_threshold, mask_threshold)
        require("onnxruntime", "infer", what="an .onnx model")
        path = Path(weights)
        if not path.is_file():
            raise InputError(f"ONNX model {path} not found (make one with `pomona export`)")
        self.session, self.config, self.size = _cached_session(path, threads)
        self.path = path
        self.score_threshold = float(score_threshold)
        self.mask_threshold = float(mask_threshold)

    def segment(self, color: np.ndarray, depth_m: np.ndarray | None = None) -> list[Instance]:
        """Instances by descending score (see :class:`pomona.segment2d.Segmenter`)."""
        color, depth = check_inputs(color, depth_m)
        if color.shape[:2] != self.size:
            h, w = self.size
            raise InputError(
                f"{self.path.name} was exported for {w}x{h} images, this one is "
                f"{color.shape[1]}x{color.shape[0]}: export the checkpoint again with "
                f"--size {color.shape[1]}x{color.shape[0]}"
            )
        outputs = self.session.run(None, {"image": input_array(color, depth, self.config)})
        named = dict(zip(_OUTPUTS, outputs, strict=True))
        return detections_to_instances(
            named["scores"],
            named["masks"],
            self.score_threshold,
            self.mask_threshold,
            self.config.label,
        )
