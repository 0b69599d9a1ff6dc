"""pomona's ONNX files: a torch module traced into one with its settings in the file's metadata
(``metadata_props``, each key ``pomona.KEY``), opened in an onnxruntime session and that
metadata read back. The Mask R-CNN's and the PointNet's exports are written and read this way."""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from pathlib import Path

from pomona.errors import InputError, require
from pomona.io.atomic import atomic_path

__all__ = ["METADATA_PREFIX", "export_with_metadata", "open_session", "read_metadata"]

METADATA_PREFIX = "pomona."


def export_with_metadata(
    module,
    args: tuple,
    out: str | Path,
    *,
    metadata: dict[str, str],
    input_names: Sequence[str],
    output_names: Sequence[str],
    dynamic_axes: dict,
    opset: int,
    what: str = "exporting to ONNX",
) -> Path:
    """Trace ``module`` on ``args`` (torch's TorchScript exporter) into the ONNX file ``out``
    (atomically), with ``metadata`` (string values) stored as ``pomona.KEY``; returns ``out``.
    ``what``: the task named when torch or onnx is missing."""
    torch = require("torch", "train", what=what)
    onnx = require("onnx", "train", what=what)
    out = Path(out)
    with atomic_path(out) as tmp, warnings.catch_warnings():
        # The tracer warns about every data-dependent shape (torchvision's detection code has
        # many), which it exports correctly.
        warnings.simplefilter("ignore")
        torch.onnx.export(
            module,
            args,
            str(tmp),
            opset_version=opset,
            input_names=list(input_names),
            output_names=list(output_names),
            dynamic_axes=dynamic_axes,
            dynamo=False,
        )
        proto = onnx.load(str(tmp))
        for key, value in metadata.items():
            entry = proto.metadata_props.add()
            entry.key, entry.value = METADATA_PREFIX + key, value
        onnx.save(proto, str(tmp))
    return out


def open_session(path: str | Path, threads: int | None = None, *, what: str = "an .onnx model"):
    """An onnxruntime ``InferenceSession`` of ``path`` on the CPU, logging errors only, with
    ``threads`` intra-op threads (None: its default); ``what``: the model named when
    onnxruntime is missing.

    Raises:
        InputError: a file onnxruntime cannot read.
    """
    ort = require("onnxruntime", "infer", what=what)
    opts = ort.SessionOptions()
    opts.log_severity_level = 3  # errors only: it warns on every run about dynamic shapes
    if threads is not None:
        opts.intra_op_num_threads = int(threads)
    try:
        return ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
    except Exception as exc:  # onnxruntime raises its own kinds for corrupt files
        raise InputError(f"{path} is not a readable ONNX model (corrupt?): {exc}") from exc


def read_metadata(session) -> dict[str, str]:
    """The ``pomona.*`` metadata of an onnxruntime ``InferenceSession``'s model, by ``KEY``
    (the prefix dropped; empty for a file pomona did not write)."""
    meta = session.get_modelmeta().custom_metadata_map
    n = len(METADATA_PREFIX)
    return {k[n:]: v for k, v in meta.items() if k.startswith(METADATA_PREFIX)}
