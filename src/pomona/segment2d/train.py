"""Training the RGB-D Mask R-CNN (:mod:`pomona.segment2d.maskrcnn`) on labelled images.

Training data, any mix of:

* **RGB-D sequence folders** in pomona's layout with instance masks: ``DIR/color/NAME.png``,
  ``DIR/depth/NAME.png`` (as ``pomona rgbd`` reads them, ``DIR/intrinsics.json`` for the depth
  scale) and ``DIR/instances/NAME.png`` (uint16, 0 = background, one id per fruit), which
  ``pomona synth rgbd`` writes;
* **video folders** as ``pomona synth video`` writes them: ``DIR/frames/NAME.png`` and
  ``DIR/instances/NAME.png`` (uint16 ids), colour only (no depth);
* **COCO instance files** (``instances.json`` with polygon or RLE masks, the images beside it or
  under ``images/``), a user's own labelled photographs; an annotation with a box but no mask
  (box-labelled datasets) is learnt as the ellipse inscribed in its box; depth, if any, as
  ``depth/STEM.png|tif|npy`` beside the file (millimetres unless ``depth_scale``), else the
  depth colormap is black.

Each iteration draws ``batch`` images at random, crops each to ``crop`` pixels square at a random
place (padding a smaller image with black), flips half of them left-right, and takes one SGD step (momentum 0.9, weight
decay 1e-4, linear warm-up, the rate divided by 10 at 75 % and 90 % of the run, gradients
clipped). Checkpoints are written atomically every ``checkpoint_every`` iterations and at the
end (``OUT/model.pt``); ``resume=True`` continues from ``OUT/model.pt`` with the same random
stream, so an interrupted run ends where an uninterrupted one would.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from pomona.errors import InputError
from pomona.io.atomic import atomic_path
from pomona.io.rgbd import DEPTH_EXTS
from pomona.segment2d.base import Instance
from pomona.segment2d.maskrcnn import (
    CHECKPOINT_FORMAT,
    MaskRCNNConfig,
    build_model,
    load_checkpoint,
    model_input,
    native_scale,
)

log = logging.getLogger(__name__)

__all__ = ["TrainConfig", "TrainingSample", "load_samples", "train_maskrcnn", "video_samples"]


@dataclass(frozen=True)
class TrainConfig:
    """Options of a training run.

    Attributes:
        iterations: SGD steps.
        batch: images per step.
        lr: peak learning rate (after ``warmup`` steps).
        warmup: steps over which the rate rises linearly to ``lr``.
        crop: images are cropped (or padded) to this many pixels square; they are seen at their
            own scale, as at inference.
        min_pixels: instances with fewer visible pixels (after cropping) are not targets.
        checkpoint_every: steps between checkpoints.
        seed: seeds the model's initialisation and the data stream.
        weights_backbone: None (from scratch) or a torchvision weights name ("DEFAULT").
        threads: torch CPU threads (None: torch's default).
    """

    iterations: int = 2000
    batch: int = 2
    lr: float = 0.01
    warmup: int = 100
    crop: int = 320
    min_pixels: int = 20
    checkpoint_every: int = 100
    seed: int = 0
    weights_backbone: str | None = None
    threads: int | None = None

    def __post_init__(self) -> None:
        if self.iterations < 1 or self.batch < 1 or self.checkpoint_every < 1:
            raise InputError("iterations, batch and checkpoint_every must be at least 1")
        if not (math.isfinite(self.lr) and self.lr > 0):
            raise InputError(f"lr must be a positive number, got {self.lr}")
        if self.crop < 64:
            raise InputError(f"crop must be at least 64 pixels, got {self.crop}")


@dataclass(frozen=True)
class TrainingSample:
    """One labelled image on disk: colour, optional depth (and its scale, units per metre) and
    where its masks come from (an instance-id PNG or COCO annotations)."""

    name: str
    color_path: Path
    depth_path: Path | None
    depth_scale: float
    instances_path: Path | None = None
    coco_masks: tuple = ()

    def load(self) -> tuple[np.ndarray, np.ndarray | None, list[np.ndarray]]:
        """``(colour (H, W, 3) uint8 RGB, depth (H, W) metres or None, masks [(H, W) bool])``."""
        from pomona.io.rgbd import read_color, read_depth

        color = read_color(self.color_path)
        depth = None
        if self.depth_path is not None:
            depth = read_depth(self.depth_path, self.depth_scale)
            if depth.shape != color.shape[:2]:
                raise InputError(
                    f"{self.name}: depth {depth.shape} and colour {color.shape[:2]} differ in size"
                )
        if self.instances_path is not None:
            ids = cv2.imread(str(self.instances_path), cv2.IMREAD_UNCHANGED)
            if ids is None or ids.shape[:2] != color.shape[:2] or ids.ndim != 2:
                raise InputError(
                    f"{self.name}: {self.instances_path} is not a single-channel instance image "
                    "of the colour image's size"
                )
            masks = [ids == k for k in np.unique(ids) if k > 0]
        else:
            masks = list(self.coco_masks)
        return color, depth, masks


def _find(folder: Path, stem: str, suffixes) -> Path | None:
    for s in suffixes:
        p = folder / f"{stem}{s}"
        if p.is_file():
            return p
    return None


def _sequence_samples(root: Path, depth_scale: float | None) -> list[TrainingSample]:
    from pomona.io.rgbd import read_rgbd_sequence

    if not (root / "instances").is_dir():
        raise InputError(
            f"{root}: an RGB-D sequence for training needs instance masks in {root}/instances/"
            " (uint16 PNG, one id per fruit), as `pomona synth rgbd` writes"
        )
    out = []
    for ref in read_rgbd_sequence(root, depth_scale=depth_scale):
        inst = _find(root / "instances", ref.name, (".png",))
        if inst is None or ref.color_path is None:
            log.warning("%s: no colour image or instance mask, left out", ref.name)
            continue
        out.append(TrainingSample(ref.name, ref.color_path, ref.depth_path, ref.depth_scale, inst))
    return out


def video_samples(root: str | Path, *, every: int = 1) -> list[TrainingSample]:
    """The labelled frames of a video folder (``pomona synth video``'s layout: ``frames/NAME.png``
    and ``instances/NAME.png``), every ``every``-th frame in name order, colour only (no depth).

    Raises:
        InputError: no ``frames/`` or ``instances/`` folder, ``every`` below 1, or no frame
            with its instance map.
    """
    root = Path(root)
    if every < 1:
        raise InputError(f"every must be at least 1, got {every}")
    if not (root / "frames").is_dir() or not (root / "instances").is_dir():
        raise InputError(
            f"{root}: a video folder for training needs frames/ and instances/ (PNG, uint16 ids "
            "per fruit), as `pomona synth video` writes"
        )
    out = []
    for color in sorted((root / "frames").glob("*.png"))[::every]:
        inst = root / "instances" / color.name
        if not inst.is_file():
            log.warning("%s: no instance map %s, left out", color, inst)
            continue
        out.append(TrainingSample(color.stem, color, None, 1.0, inst))
    if not out:
        raise InputError(f"{root}: no frame in frames/ has its instance map in instances/")
    return out


def _coco_samples(path: Path, depth_scale: float | None, category: str | None):
    from pomona.io.coco import ellipse_in_box, read_coco

    images, anns = read_coco(path)
    sizes = {im.id: (im.height, im.width) for im in images}
    by_image: dict[int, list[np.ndarray]] = {}
    n_boxed = 0
    for a in anns:
        if category is not None and a.category != category:
            continue
        mask = a.mask
        if not mask.any():
            # Box-only labels (many orchard datasets): a round fruit's box holds its ellipse.
            mask = ellipse_in_box(a.bbox_xywh, *sizes[a.image_id])
            if not mask.any():
                log.warning("%s: annotation %d has neither a mask nor a box, left out", path, a.id)
                continue
            n_boxed += 1
        by_image.setdefault(a.image_id, []).append(mask)
    if n_boxed:
        log.warning(
            "%s: %d annotations have a box but no mask; trained on the ellipse inscribed in each box",
            path,
            n_boxed,
        )
    out = []
    for im in images:
        name = Path(im.file_name)
        color = next(
            (p for p in (path.parent / name, path.parent / "images" / name) if p.is_file()), None
        )
        if color is None:
            raise InputError(f"{path}: image {im.file_name} not found beside it or in images/")
        depth = _find(path.parent / "depth", name.stem, DEPTH_EXTS)
        out.append(
            TrainingSample(
                name.stem,
                color,
                depth,
                1000.0 if depth_scale is None else depth_scale,
                coco_masks=tuple(by_image.get(im.id, [])),
            )
        )
    return out


def load_samples(
    sources: Sequence[str | Path], *, depth_scale: float | None = None, category: str | None = None
) -> list[TrainingSample]:
    """The labelled images of RGB-D sequence folders and COCO files (module docstring).

    Args:
        sources: folders (pomona RGB-D sequences with ``instances/``, or video folders with
            ``frames/`` and ``instances/``) and ``.json`` COCO files.
        depth_scale: depth units per metre (default: the sequence's, else 1000).
        category: of COCO files, only annotations of this category (default: all).
    """
    samples: list[TrainingSample] = []
    for src in sources:
        p = Path(src)
        if p.is_dir() and (p / "frames").is_dir() and not (p / "color").is_dir():
            samples += video_samples(p)
        elif p.is_dir():
            samples += _sequence_samples(p, depth_scale)
        elif p.is_file() and p.suffix.lower() == ".json":
            samples += _coco_samples(p, depth_scale, category)
        else:
            raise InputError(f"training data {p}: not a sequence folder or a COCO .json file")
    if not samples:
        raise InputError("no labelled images found in " + ", ".join(map(str, sources)))
    return samples


def _augment(color, depth, masks, cfg: TrainConfig, rng: np.random.Generator):
    """A random ``cfg.crop`` square crop (black padding where the image is smaller) and
    left-right flip of one sample."""
    h, w = color.shape[:2]
    c = cfg.crop
    y0, x0 = int(rng.integers(0, max(h - c, 0) + 1)), int(rng.integers(0, max(w - c, 0) + 1))
    ch, cw = min(h, c), min(w, c)

    def cut(a):
        out = np.zeros((c, c, *a.shape[2:]), a.dtype)
        out[:ch, :cw] = a[y0 : y0 + ch, x0 : x0 + cw]
        return out

    color = cut(color)
    depth = None if depth is None else cut(depth)
    masks = [cut(m) for m in masks]
    if rng.random() < 0.5:
        color = color[:, ::-1]
        depth = None if depth is None else depth[:, ::-1]
        masks = [m[:, ::-1] for m in masks]
    return np.ascontiguousarray(color), depth, masks


def _target(masks: list[np.ndarray], min_pixels: int, shape):
    import torch

    masks = [m for m in masks if int(m.sum()) >= min_pixels]
    boxes = [Instance.from_mask(m, 1.0).box_xyxy for m in masks]
    stack = np.array(masks, dtype=np.uint8).reshape(-1, *shape)
    return {
        "boxes": torch.tensor(np.array(boxes, np.float32).reshape(-1, 4)),
        "labels": torch.ones(len(masks), dtype=torch.int64),
        "masks": torch.from_numpy(stack),
    }


def _lr_at(it: int, cfg: TrainConfig) -> float:
    warm = min(1.0, (it + 1) / max(cfg.warmup, 1))
    decay = 0.1 ** ((it >= 0.75 * cfg.iterations) + (it >= 0.9 * cfg.iterations))
    return cfg.lr * warm * decay


def _save(path: Path, model, optimizer, it: int, rng, model_cfg, cfg: TrainConfig, losses):
    import torch

    ckpt = {
        "format": CHECKPOINT_FORMAT,
        "config": dataclasses.asdict(model_cfg),
        "train": dataclasses.asdict(cfg),
        "iteration": it,
        "model": model.state_dict(),
        "optimizer": optimizer.state_dict(),
        "torch_rng": torch.get_rng_state(),
        "numpy_rng": rng.bit_generator.state,
        "losses": losses,
    }
    with atomic_path(path) as tmp:
        torch.save(ckpt, tmp)


def train_maskrcnn(
    samples: Sequence[TrainingSample],
    out_dir: str | Path,
    *,
    model_config: MaskRCNNConfig | None = None,
    config: TrainConfig | None = None,
    resume: bool = False,
    progress: Callable[[int, int, dict], None] | None = None,
) -> Path:
    """Train (or go on training) a Mask R-CNN; returns the checkpoint ``OUT/model.pt``.

    Args:
        samples: the labelled images (:func:`load_samples`).
        out_dir: where ``model.pt`` is written.
        model_config: the architecture (ignored when resuming: the checkpoint's is used).
        config: the run's options.
        resume: continue from ``OUT/model.pt`` (its iteration, optimiser and random state).
        progress: called as ``progress(iteration, iterations, losses)`` after each step, the
            losses a dict of floats (their running means).
    """
    import torch

    cfg = config or TrainConfig()
    if not samples:
        raise InputError("no training samples")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    path = out / "model.pt"
    if cfg.threads is not None:
        torch.set_num_threads(int(cfg.threads))
    rng = np.random.default_rng(cfg.seed)
    start = 0
    losses: dict[str, float] = {}
    if resume and path.exists():
        model, model_cfg, ckpt = load_checkpoint(path)
        start = int(ckpt["iteration"])
        rng.bit_generator.state = ckpt["numpy_rng"]
        torch.set_rng_state(ckpt["torch_rng"])
        losses = dict(ckpt.get("losses", {}))
    else:
        model_cfg = model_config or MaskRCNNConfig()
        torch.manual_seed(cfg.seed)
        model = build_model(model_cfg, weights_backbone=cfg.weights_backbone)
    params = [p for p in model.parameters() if p.requires_grad]
    optimizer = torch.optim.SGD(params, lr=cfg.lr, momentum=0.9, weight_decay=1e-4)
    if start:
        optimizer.load_state_dict(ckpt["optimizer"])
    model.train()
    native_scale(model, cfg.crop, cfg.crop)
    for it in range(start, cfg.iterations):
        images, targets = [], []
        for k in rng.integers(0, len(samples), size=cfg.batch):
            color, depth, masks = samples[int(k)].load()
            color, depth, masks = _augment(color, depth, masks, cfg, rng)
            images.append(model_input(color, depth, model_cfg))
            targets.append(_target(masks, cfg.min_pixels, color.shape[:2]))
        for group in optimizer.param_groups:
            group["lr"] = _lr_at(it, cfg)
        parts = model(images, targets)
        loss = sum(parts.values())
        if not torch.isfinite(loss):
            raise InputError(
                f"training diverged at iteration {it + 1} (loss {float(loss)}); lower --lr"
            )
        optimizer.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, 10.0)
        optimizer.step()
        for name, v in [("loss", loss), *parts.items()]:
            v = float(v.detach())
            losses[name] = 0.9 * losses.get(name, v) + 0.1 * v
        done = it + 1
        if done % cfg.checkpoint_every == 0 or done == cfg.iterations:
            _save(path, model, optimizer, done, rng, model_cfg, cfg, losses)
        if progress:
            progress(done, cfg.iterations, losses)
    return path
