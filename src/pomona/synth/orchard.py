"""A synthetic orchard: many trees' RGB-D sequences and the manifest ``pomona batch`` reads.

Layout written by :func:`write_orchard` (``DIR``)::

    manifest.csv            tree,path,row,block,date (paths relative to DIR)
    trees/TREE/             one RGB-D sequence folder per tree (``TREE@DATE`` with dates):
                            color/, depth/, intrinsics.json, truth.json (as ``pomona synth rgbd``
                            writes them, without its labels)

Trees stand in rows of :attr:`OrchardSpec.trees_per_row`, two rows to a block (A, B, ...). With
several dates every tree is recorded once per date, its fruits grown between them (their true
diameters drawn from :attr:`OrchardSpec.apple_diameter_m` times the date's growth factor), so the
orchard report has a season to show.
"""

from __future__ import annotations

import csv
import datetime as dt
import io
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pomona.errors import InputError
from pomona.io.atomic import write_text_atomic
from pomona.synth.dataset import RGBDDatasetSpec, write_rgbd_dataset
from pomona.synth.sensors import get_sensor

__all__ = ["OrchardSpec", "write_orchard", "write_tree"]


@dataclass(frozen=True)
class OrchardSpec:
    """What :func:`write_orchard` generates.

    Attributes:
        trees: number of trees.
        frames: frames per tree's sequence.
        resolution: (width, height) of the frames, the sensor's aspect (Kinect v2: 512x424,
            256x212, 128x106).
        n_fruits, n_leaves: each tree's scene.
        sensor: the simulated sensor.
        seed: seed of everything; tree ``i`` uses ``seed + i``.
        dates: ISO dates each tree is recorded on (empty: once, without a date).
        growth: the fruits' size on each date relative to the last (one per date; empty: all
            1), e.g. (0.8, 0.9, 1.0).
        apple_diameter_m: (min, max) of the fruits' true diameters on the last date.
        trees_per_row: trees in a row; two rows make a block.
    """

    trees: int = 3
    frames: int = 2
    resolution: tuple[int, int] = (256, 212)
    n_fruits: int = 10
    n_leaves: int = 150
    sensor: str = "kinect_v2"
    seed: int = 0
    dates: tuple[str, ...] = ()
    growth: tuple[float, ...] = ()
    apple_diameter_m: tuple[float, float] = (0.065, 0.090)
    trees_per_row: int = 10

    def __post_init__(self) -> None:
        if not 1 <= self.trees <= 100000 or not 1 <= self.frames <= 10000:
            raise InputError(
                f"an orchard needs 1-100000 trees of 1-10000 frames, got {self.trees} trees of "
                f"{self.frames} frames"
            )
        if self.growth and len(self.growth) != len(self.dates):
            raise InputError(f"growth needs one factor per date, got {self.growth} {self.dates}")
        if any(not 0.2 <= g <= 2.0 for g in self.growth):
            raise InputError(f"growth factors must lie in 0.2-2, got {self.growth}")
        for d in self.dates:
            try:
                dt.date.fromisoformat(d)
            except ValueError:
                raise InputError(f"date {d!r} is not a date YYYY-MM-DD") from None
        if self.trees_per_row < 1:
            raise InputError(f"trees_per_row must be >= 1, got {self.trees_per_row}")
        get_sensor(self.sensor)


def write_tree(out_dir: str | Path, spec: OrchardSpec, seed: int, growth: float = 1.0) -> dict:
    """One tree's RGB-D sequence folder (``color/``, ``depth/``, ``intrinsics.json``,
    ``truth.json``: :func:`pomona.synth.dataset.write_rgbd_dataset`'s bare sequence); the same
    ``seed`` gives the same tree and camera path at every growth. Returns truth.json."""
    lo, hi = spec.apple_diameter_m
    tree = RGBDDatasetSpec(
        frames=spec.frames,
        sensor=spec.sensor,
        seed=seed,
        n_fruits=spec.n_fruits,
        n_leaves=spec.n_leaves,
        resolution=spec.resolution,
        apple_diameter_m=(lo * growth, hi * growth),
        labels=False,
    )
    return write_rgbd_dataset(out_dir, tree)


def write_orchard(out_dir: str | Path, spec: OrchardSpec, progress=None) -> Path:
    """Write the orchard (module docstring) and return its manifest's path;
    ``progress(done, total, tree)`` after each recording."""
    out = Path(out_dir)
    dates = spec.dates or (None,)
    growth = spec.growth or (1.0,) * len(dates)
    rows = []
    total = spec.trees * len(dates)
    for i in range(spec.trees):
        tree = f"T{i + 1:03d}"
        row = i // spec.trees_per_row + 1
        block = chr(ord("A") + ((row - 1) // 2) % 26)
        for date, g in zip(dates, growth, strict=True):
            rel = f"trees/{tree}" + (f"@{date}" if date else "")
            write_tree(out / rel, spec, spec.seed + i, float(g))
            rows.append([tree, rel, row, block, date or ""])
            if progress:
                progress(len(rows), total, tree)
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["tree", "path", "row", "block", "date"])
    w.writerows(rows)
    manifest = out / "manifest.csv"
    write_text_atomic(manifest, buf.getvalue())
    return manifest


def diameters_mm(truth: dict) -> np.ndarray:
    """The true diameters (mm) of a tree's fruits seen in any frame of its ``truth.json``."""
    seen = {f["id"] for fr in truth["frames"] for f in fr["fruits"] if f["visible_pixels"]}
    return np.array([f["diameter_mm"] for f in truth["scene"]["fruits"] if f["id"] in seen])
