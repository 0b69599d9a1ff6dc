"""Training a PointNet of the learned 3D stage (torch), with validation as it goes.

The labelled frames (:func:`pomona.pointnet.data.load_frames`) are split by frame into training
and validation (``val_fraction``, at least one frame each where there are two), and cut into
clusters once (:func:`pomona.pointnet.data.cut_clusters`). Each step draws ``batch`` training
clusters, augments them (:func:`pomona.pointnet.data.augment`), samples ``n_points`` of each
and takes an Adam step on the multi-task loss (:func:`pomona.pointnet.model.multitask_loss`;
the rate divided by 10 for the last fifth). Every ``checkpoint_every`` steps and at the end the
validation clusters are scored (loss, point precision / recall / F1 at 0.5, the box centre's
RMS error a centre-view axis, which becomes the box centre's stated uncertainty) and
``OUT/pointnet.pt`` is written atomically; ``resume=True`` goes on from it with the same random
stream, so an interrupted run ends where an uninterrupted one would.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pomona.errors import InputError, require
from pomona.io.atomic import atomic_path
from pomona.pointnet.config import PointNetConfig
from pomona.pointnet.data import (
    AugmentConfig,
    Cluster,
    CutConfig,
    LabelledFrame,
    augment,
    cut_clusters,
)
from pomona.pointnet.inputs import make_batch, sample_once, to_normalised

log = logging.getLogger(__name__)

__all__ = ["CHECKPOINT_FORMAT", "TrainConfig", "load_checkpoint", "split_clusters", "train"]

CHECKPOINT_FORMAT = "pomona-pointnet"


@dataclass(frozen=True)
class TrainConfig:
    """Options of a training run.

    Attributes:
        iterations: Adam steps.
        batch: clusters per step.
        lr: learning rate (divided by 10 for the last fifth of the run).
        checkpoint_every: steps between validations and checkpoints.
        val_fraction: share of the frames held out for validation.
        seed: seeds the split, the cut, the initialisation and the data stream.
        threads: torch CPU threads (None: torch's default).
        cut: how clusters are cut from the frames; augment: the augmentation.
    """

    iterations: int = 3000
    batch: int = 32
    lr: float = 1e-3
    checkpoint_every: int = 200
    val_fraction: float = 0.15
    seed: int = 0
    threads: int | None = None
    cut: CutConfig = field(default_factory=CutConfig)
    augment: AugmentConfig = field(default_factory=AugmentConfig)

    def __post_init__(self) -> None:
        if self.iterations < 1 or self.batch < 1 or self.checkpoint_every < 1:
            raise InputError("iterations, batch and checkpoint_every must be at least 1")
        if not (math.isfinite(self.lr) and self.lr > 0):
            raise InputError(f"lr must be a positive number, got {self.lr}")
        if not 0 <= self.val_fraction < 1:
            raise InputError(f"val_fraction must lie in [0, 1), got {self.val_fraction}")


def split_clusters(
    frames: Sequence[LabelledFrame], variant: str, cfg: TrainConfig
) -> tuple[list[Cluster], list[Cluster]]:
    """(training, validation) clusters: frames held out whole for validation (none where there
    is one frame: then the training clusters are validated on)."""
    rng = np.random.default_rng(cfg.seed)
    order = rng.permutation(len(frames))
    n_val = 0 if len(frames) < 2 else max(1, round(cfg.val_fraction * len(frames)))
    n_val = min(n_val, len(frames) - 1) if cfg.val_fraction > 0 else 0
    val_idx = set(order[:n_val].tolist())
    train, val = [], []
    for i, fr in enumerate(frames):
        (val if i in val_idx else train).extend(cut_clusters(fr, variant, cfg.cut, rng))
    if not train:
        raise InputError(
            "no training clusters: no labelled fruit has enough depth points "
            f"(at least {cfg.cut.min_points}) in the frames given"
        )
    return train, (val or train)


def _tensors(clusters: list[Cluster], cfg: PointNetConfig, rng: np.random.Generator):
    """(inputs, labels, centres, sizes, box weights) torch tensors of one row per cluster."""
    import torch

    rows = [[sample_once(len(c.points), cfg.n_points, rng)] for c in clusters]
    batch = make_batch([c.points for c in clusters], [c.frame for c in clusters], cfg, rows)
    labels = np.array([c.labels[r[0]] for c, r in zip(clusters, rows, strict=True)], np.float32)
    has = np.array([c.center is not None for c in clusters])
    centers_cam = np.array([c.center if c.center is not None else np.zeros(3) for c in clusters])
    centers = to_normalised(batch, centers_cam, cfg)
    sizes = np.array([[(c.diameter or 0.0) / cfg.scale] * 3 for c in clusters], np.float32)
    feeds = {k: torch.from_numpy(v) for k, v in batch.feeds().items()}
    return (
        feeds,
        torch.from_numpy(labels),
        torch.from_numpy(centers),
        torch.from_numpy(sizes),
        torch.from_numpy(has.astype(np.float32)),
    )


def _run(model, feeds):
    return model(feeds["points"], feeds["uv"], feeds["image"], feeds["range"])


def validate(model, clusters: list[Cluster], cfg: PointNetConfig, chunk: int = 64) -> dict:
    """Loss, point precision / recall / F1 (probability 0.5), the share of fruit points and the
    box centre's RMS error a centre-view axis (metres) on ``clusters`` (one fixed sample of
    each)."""
    import torch

    from pomona.pointnet.model import multitask_loss

    rng = np.random.default_rng(12345)
    tp = fp = fn = tn = 0.0
    loss, sq, n_box = 0.0, np.zeros(3), 0
    with torch.no_grad():
        for k in range(0, len(clusters), chunk):
            part = clusters[k : k + chunk]
            feeds, labels, centers, sizes, has = _tensors(part, cfg, rng)
            out = _run(model, feeds)
            loss += float(multitask_loss(out, labels, centers, sizes, has)["loss"]) * len(part)
            pred = out[0] > 0
            truth = labels > 0.5
            tp += float((pred & truth).sum())
            fp += float((pred & ~truth).sum())
            fn += float((~pred & truth).sum())
            tn += float((~pred & ~truth).sum())
            m = has > 0
            sq += (((out[2] - centers)[m] * cfg.scale) ** 2).sum(dim=0).numpy()
            n_box += int(m.sum())
    p = tp / max(tp + fp, 1.0)
    r = tp / max(tp + fn, 1.0)
    return {
        "val_loss": loss / max(len(clusters), 1),
        "share": (tp + fn) / max(tp + fp + fn + tn, 1.0),
        "precision": p,
        "recall": r,
        "f1": 2 * p * r / max(p + r, 1e-12),
        "center_rms_m": (np.sqrt(sq / n_box) if n_box else np.full(3, np.nan)).tolist(),
    }


def _save(path: Path, state: dict) -> None:
    import torch

    with atomic_path(path) as tmp:
        torch.save(state, tmp)


def load_checkpoint(path: str | Path, ckpt: dict | None = None):
    """``(model in eval mode, config, checkpoint dict)`` of a ``pointnet.pt``; InputError for a
    missing, unreadable or foreign file (a Mask R-CNN's says so). ``ckpt``: the file's contents
    already read (``torch.load``), not read again."""
    torch = require("torch", "train", what="a PointNet .pt model")
    from pomona.pointnet.model import FrustumPointNet

    p = Path(path)
    if ckpt is None and not p.is_file():
        raise InputError(
            f"PointNet model {p} not found (train one with `pomona train pointnet DATA --out M`)"
        )
    try:
        ckpt = torch.load(p, map_location="cpu", weights_only=True) if ckpt is None else ckpt
    except Exception as exc:  # a truncated or foreign file: torch raises many kinds
        raise InputError(f"{p} is not a readable PointNet model (corrupt?): {exc}") from exc
    kind = ckpt.get("format") if isinstance(ckpt, dict) else None
    if kind != CHECKPOINT_FORMAT:
        what = "a Mask R-CNN checkpoint" if kind == "pomona-maskrcnn" else "no pomona PointNet"
        raise InputError(
            f"{p} is {what}, not a PointNet model (`pomona train pointnet` writes one)"
        )
    cfg = PointNetConfig.from_dict(ckpt["config"])
    model = FrustumPointNet(cfg)
    try:
        model.load_state_dict(ckpt["model"])
    except RuntimeError as exc:
        raise InputError(f"{p}: weights do not fit the saved architecture: {exc}") from exc
    model.eval()
    return model, cfg, ckpt


def train(
    frames: Sequence[LabelledFrame],
    out_dir: str | Path,
    *,
    model_config: PointNetConfig | None = None,
    config: TrainConfig | None = None,
    resume: bool = False,
    progress: Callable[[int, int, dict], None] | None = None,
) -> Path:
    """Train (or go on training) a PointNet; returns ``OUT/pointnet.pt``.

    Args:
        frames: the labelled frames (:func:`pomona.pointnet.data.load_frames`).
        model_config: the architecture (ignored when resuming: the checkpoint's is used).
        config: the run's options.
        resume: go on from ``OUT/pointnet.pt`` (its step, optimiser and random state).
        progress: ``progress(step, iterations, losses)`` after each step: running means of the
            loss terms, with the latest validation's figures (``val_loss``, ``f1``, ...).
    """
    torch = require("torch", "train", what="training a PointNet")
    from pomona.pointnet.model import FrustumPointNet, multitask_loss

    cfg = config or TrainConfig()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    path = out / "pointnet.pt"
    if cfg.threads is not None:
        torch.set_num_threads(int(cfg.threads))
    ckpt = load_checkpoint(path)[2] if resume and path.exists() else None
    model_cfg = PointNetConfig.from_dict(ckpt["config"]) if ckpt else model_config
    model_cfg = model_cfg or PointNetConfig()
    train_set, val_set = split_clusters(frames, model_cfg.variant, cfg)
    torch.manual_seed(cfg.seed)
    model = FrustumPointNet(model_cfg)
    optimizer = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    rng = np.random.default_rng(cfg.seed + 1)
    start, losses, val = 0, {}, {}
    if ckpt:
        model.load_state_dict(ckpt["model"])
        optimizer.load_state_dict(ckpt["optimizer"])
        start, losses, val = int(ckpt["iteration"]), dict(ckpt["losses"]), dict(ckpt["val"])
        rng.bit_generator.state = ckpt["numpy_rng"]
        torch.set_rng_state(ckpt["torch_rng"])
    for it in range(start, cfg.iterations):
        model.train()
        pick = rng.integers(0, len(train_set), size=cfg.batch)
        draws = [augment(train_set[int(k)], cfg.augment, rng) for k in pick]
        feeds, labels, centers, sizes, has = _tensors(draws, model_cfg, rng)
        for group in optimizer.param_groups:
            group["lr"] = cfg.lr * (0.1 if it >= 0.8 * cfg.iterations else 1.0)
        parts = multitask_loss(_run(model, feeds), labels, centers, sizes, has)
        if not torch.isfinite(parts["loss"]):
            raise InputError(f"training diverged at step {it + 1}; lower --lr")
        optimizer.zero_grad()
        parts["loss"].backward()
        optimizer.step()
        for name, v in parts.items():
            v = float(v.detach())
            losses[name] = 0.9 * losses.get(name, v) + 0.1 * v
        done = it + 1
        if done % cfg.checkpoint_every == 0 or done == cfg.iterations:
            model.eval()
            val = validate(model, val_set, model_cfg)
            state = {
                "format": CHECKPOINT_FORMAT,
                "config": model_cfg.to_dict(),
                "train": dataclasses.asdict(cfg),
                "iteration": done,
                "model": model.state_dict(),
                "optimizer": optimizer.state_dict(),
                "torch_rng": torch.get_rng_state(),
                "numpy_rng": rng.bit_generator.state,
                "losses": losses,
                "val": val,
                "clusters": [len(train_set), len(val_set)],
            }
            _save(path, state)
        if progress:
            progress(done, cfg.iterations, {**losses, **val})
    return path
