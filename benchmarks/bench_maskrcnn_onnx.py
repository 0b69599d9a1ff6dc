"""The learned segmenter on onnxruntime (an ONNX export) against torch, same checkpoint, same frames.

Two seeded synthetic sets of the RGB-D benchmark's kinds (``bench_rgbd.SETS``): Kinect v2 at
512x424 and Azure Kinect at 1280x720. The checkpoint is exported once per image size
(:func:`pomona.segment2d.maskrcnn_onnx.export_onnx`), then every frame is segmented by the torch
segmenter (the baseline) and by the ONNX one, interleaved, each ``--repeats`` times, one CPU
thread each (``threads=1``); a frame's time is its fastest repeat. Agreement: the same number
of instances, the largest score difference and the mask pixels that differ.

Run: .venv/bin/python benchmarks/bench_maskrcnn_onnx.py --model MODEL_PT [--repeats 3]
(MODEL_PT from ``benchmarks/train_synthetic.py`` or ``pomona train``; needs the train and infer
extras.)
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from bench_rgbd import make_sets
from pomona.io.rgbd import read_rgbd_sequence
from pomona.segment2d import make_segmenter
from pomona.segment2d.maskrcnn_onnx import export_onnx

KINDS = ("kinect-apple", "azure-apple")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", required=True, help="a pomona train checkpoint (model.pt)")
    ap.add_argument("--repeats", type=int, default=3, help="timed runs per frame (3)")
    args = ap.parse_args()
    torch_seg = make_segmenter("maskrcnn", weights=args.model, threads=1)
    print(
        f"{'set':<14} {'size':>9} {'frames':>6} {'torch ms':>9} {'onnx ms':>8} {'speed-up':>8}"
        f" {'export s':>8} {'MB':>5}  agreement"
    )
    with tempfile.TemporaryDirectory() as tmp:
        for name, folder in make_sets(Path(tmp), quick=False, names=KINDS):
            loaded = [ref.load() for ref in read_rgbd_sequence(folder)]
            h, w = loaded[0].color.shape[:2]
            onnx_path = Path(tmp) / f"{name}.onnx"
            t0 = time.perf_counter()
            export_onnx(args.model, onnx_path, height=h, width=w)
            export_s = time.perf_counter() - t0
            onnx_seg = make_segmenter("maskrcnn", weights=str(onnx_path), threads=1)
            t_torch, t_onnx = [], []
            counts_equal, score_diff, pixels_differ = True, 0.0, 0
            for fr in loaded:
                onnx_seg.segment(fr.color, fr.depth_m)  # warm up both on this size
                torch_seg.segment(fr.color, fr.depth_m)
                best_t = best_o = np.inf
                for _ in range(args.repeats):
                    t0 = time.perf_counter()
                    a = torch_seg.segment(fr.color, fr.depth_m)
                    best_t = min(best_t, time.perf_counter() - t0)
                    t0 = time.perf_counter()
                    b = onnx_seg.segment(fr.color, fr.depth_m)
                    best_o = min(best_o, time.perf_counter() - t0)
                t_torch.append(best_t)
                t_onnx.append(best_o)
                counts_equal &= len(a) == len(b)
                for x, y in zip(a, b, strict=False):
                    score_diff = max(score_diff, abs(x.score - y.score))
                    pixels_differ += int((x.mask != y.mask).sum())
            mt, mo = np.median(t_torch) * 1000, np.median(t_onnx) * 1000
            agree = (
                f"{'same' if counts_equal else 'DIFFERENT'} counts, scores within "
                f"{score_diff:.1e}, {pixels_differ} mask pixels differ"
            )
            size_mb = onnx_path.stat().st_size / 2**20
            print(
                f"{name:<14} {w:>4}x{h:<4} {len(loaded):>6} {mt:>9.0f} {mo:>8.0f} "
                f"{mt / mo:>7.2f}x {export_s:>8.1f} {size_mb:>5.0f}  {agree}"
            )
    print(f"checkpoint {Path(args.model).stat().st_size / 2**20:.0f} MB (with optimiser state)")


if __name__ == "__main__":
    main()
