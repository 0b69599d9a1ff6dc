"""The training scripts' shared run: pomona's Mask R-CNN trainer with a printed progress line."""

from __future__ import annotations

import time
from pathlib import Path

from pomona.segment2d.maskrcnn import MaskRCNNConfig
from pomona.segment2d.train import TrainConfig, TrainingSample, train_maskrcnn


def train_printing(
    samples: list[TrainingSample],
    out: Path,
    model: MaskRCNNConfig,
    cfg: TrainConfig,
    *,
    resume: bool,
    t0: float,
    every: int = 50,
) -> Path:
    """Train, printing steps done, seconds since ``t0`` (``time.perf_counter``) and the loss every
    ``every`` steps and at the end; returns the model's path."""

    def progress(done: int, total: int, losses: dict) -> None:
        if done % every == 0 or done == total:
            print(
                f"{done:5d}/{total} {time.perf_counter() - t0:6.0f} s  loss {losses['loss']:.3f}",
                flush=True,
            )

    path = train_maskrcnn(
        samples, out, model_config=model, config=cfg, resume=resume, progress=progress
    )
    print(f"model in {path} (total {time.perf_counter() - t0:.0f} s)")
    return path
