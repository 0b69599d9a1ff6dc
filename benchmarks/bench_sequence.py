"""Throughput of ``pomona rgbd`` over a sequence: frames in worker processes (``--jobs``) vs one by one.

A seeded synthetic sequence (Kinect v2 512x424, one apple tree, cloudy) is run through
:func:`pomona.pipelines.sequence.run_sequence` with ``jobs=1`` (the baseline, in this process) and
with more worker processes, each into a fresh output folder, in the same process and session.
Wall time includes everything a user waits for: reading the frames, the road, the overlays, point
clouds and per-frame JSON, the summary and the report (and, with workers, starting them: each
is a fresh interpreter that imports pomona and loads its compiled code from numba's cache).
The fruits written must be identical to the serial run's: the table says so.

Run: .venv/bin/python benchmarks/bench_sequence.py [--frames 12] [--jobs 2 4]
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse
import json
import tempfile
import time
from pathlib import Path

import cv2

from pomona.io.rgbd import read_rgbd_sequence
from pomona.pipelines.sequence import run_sequence
from pomona.synth.dataset import RGBDDatasetSpec, write_rgbd_dataset

cv2.setNumThreads(1)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=12, help="frames in the sequence (12)")
    ap.add_argument("--jobs", type=int, nargs="+", default=[2], help="worker counts to time (2)")
    args = ap.parse_args()
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        seq = root / "seq"
        spec = RGBDDatasetSpec(frames=args.frames, sensor="kinect_v2", seed=11, cultivars=("red",))
        write_rgbd_dataset(seq, spec)
        frames = list(read_rgbd_sequence(seq))
        print(f"generated {len(frames)} frames in {time.perf_counter() - t0:.0f} s; "
              f"{os.cpu_count()} CPUs")  # fmt: skip
        # Warm numba's on-disk cache (a first run after an install compiles for ~15 s).
        run_sequence(frames[:1], root / "warm", jobs=1)
        rows = []
        for jobs in [1, *args.jobs]:
            out = root / f"out{jobs}"
            t = time.perf_counter()
            summary = run_sequence(frames, out, jobs=jobs)
            wall = time.perf_counter() - t
            fruits = json.loads((out / "fruits.json").read_text())["fruits"]
            rows.append((jobs, wall, len(summary.records), fruits))
        base_wall, base_fruits = rows[0][1], rows[0][3]
        print(f"\n{'jobs':>4} {'wall s':>8} {'s/frame':>8} {'fruits':>6} {'speed-up':>8} same")
        for jobs, wall, n, fruits in rows:
            print(
                f"{jobs:>4} {wall:8.1f} {wall / len(frames):8.2f} {n:6d} "
                f"{base_wall / wall:7.2f}x {fruits == base_fruits}"
            )
    print(f"(total {time.perf_counter() - t0:.0f} s)")


if __name__ == "__main__":
    main()
