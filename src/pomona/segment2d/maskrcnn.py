"""The learned 2D stage: an RGB-D feature-fusion Mask R-CNN (torchvision), depth fed as a jet colormap.

As in the pomegranate paper, the depth image is drawn as a jet colormap (:func:`depth_jet`), so that
it looks like a colour image to a convolutional trunk (and an ImageNet-trained trunk can start
from its weights). Two ResNet trunks, one for the colour image and one for the depth colormap,
run side by side; at each of their four stages the two feature maps are concatenated and fused
by a 1x1 convolution, and the fused maps feed a feature pyramid (FPN) and torchvision's Mask
R-CNN heads (region proposals, boxes, masks). With ``use_depth=False`` only the colour trunk
exists (a plain Mask R-CNN).

Inference runs on torch (:class:`MaskRCNNSegmenter`, a ``.pt`` checkpoint) or, without torch,
on onnxruntime (a model exported by :func:`pomona.segment2d.maskrcnn_onnx.export_onnx`,
``pomona export``; the ``infer`` extra): :func:`learned_segmenter` picks by the file's suffix.

Weights: ``weights_backbone="DEFAULT"`` starts both trunks from torchvision's ImageNet weights
(downloaded once by torchvision's weights API; trunks then use frozen batch norm, torchvision's
convention); ``None`` starts from scratch with group norm (no download: what the tests and this
project's CPU machine use). Models are trained with :mod:`pomona.segment2d.train`
(``pomona train``) on labelled images and saved as a checkpoint that
:class:`MaskRCNNSegmenter` loads. Needs the ``train`` extra (``pip install 'pomona[train]'``:
torch and torchvision).

Units: depth in metres; images (H, W, 3) uint8 RGB.
"""

from __future__ import annotations

import dataclasses
import math
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from pomona.errors import InputError, require
from pomona.segment2d.base import Instance, check_inputs, register_segmenter

__all__ = [
    "SMALL_HEADS",
    "CombinedSegmenter",
    "MaskRCNNConfig",
    "MaskRCNNSegmenter",
    "build_model",
    "depth_jet",
    "input_array",
    "learned_segmenter",
    "load_checkpoint",
    "model_input",
    "native_scale",
]

CHECKPOINT_FORMAT = "pomona-maskrcnn"
# Narrower pyramid and heads than torchvision's (256 channels, 1024-wide box head): a training
# step 2.7x faster on a CPU (ResNet-18, 320-pixel crops), for CPU training (``pomona train
# --small-heads``).
SMALL_HEADS = {"fpn_channels": 128, "mask_head_channels": 128, "box_head_features": 512}


@dataclass(frozen=True)
class MaskRCNNConfig:
    """The architecture of the RGB-D Mask R-CNN (saved with its weights).

    Attributes:
        backbone: "resnet18", "resnet34" or "resnet50" (each trunk).
        use_depth: a second trunk for the depth colormap, fused with the colour trunk.
        depth_range_m: (near, far) depths mapped onto the colormap's ends; missing depth is black.
        fpn_channels: channels of the feature pyramid.
        anchor_sizes: anchor box sides (pixels), one per pyramid level. Images are seen at
            their own scale (no resizing), so these are the fruit sizes in pixels it can find.
        mask_head_channels: channels of the four convolutions of the mask head (torchvision's:
            256; fewer train faster on a CPU).
        box_head_features: width of the box head's two fully connected layers (torchvision's:
            1024).
        label: class name given to the detections.
    """

    backbone: str = "resnet50"
    use_depth: bool = True
    depth_range_m: tuple[float, float] = (0.3, 3.0)
    fpn_channels: int = 256
    anchor_sizes: tuple[int, ...] = (16, 32, 64, 128, 256)
    mask_head_channels: int = 256
    box_head_features: int = 1024
    label: str = "apple"

    def __post_init__(self) -> None:
        if self.backbone not in _TRUNK_CHANNELS:
            raise InputError(
                f"backbone must be one of {', '.join(_TRUNK_CHANNELS)}, got {self.backbone!r}"
            )
        near, far = self.depth_range_m
        if not (math.isfinite(near) and math.isfinite(far) and 0 <= near < far):
            raise InputError(
                f"depth_range_m needs 0 <= near < far metres, got {self.depth_range_m}"
            )
        if min(self.fpn_channels, self.mask_head_channels, self.box_head_features) < 8:
            raise InputError("fpn_channels, mask_head_channels and box_head_features must be >= 8")
        if len(self.anchor_sizes) != 5 or min(self.anchor_sizes) <= 0:
            raise InputError(f"anchor_sizes needs 5 positive sizes, got {self.anchor_sizes}")

    @classmethod
    def from_dict(cls, d: dict) -> MaskRCNNConfig:
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise InputError(f"unknown Mask R-CNN options {sorted(unknown)}")
        d = dict(d)
        for key in ("depth_range_m", "anchor_sizes"):
            if key in d:
                d[key] = tuple(d[key])
        return cls(**d)


_TRUNK_CHANNELS = {"resnet18": 64, "resnet34": 64, "resnet50": 256}


def depth_jet(depth_m: np.ndarray | None, shape: tuple[int, int], depth_range_m) -> np.ndarray:
    """(H, W, 3) uint8 RGB jet colormap of a depth image: ``near`` blue ... ``far`` red, missing
    (0, NaN) or no depth at all (``depth_m`` None) black.

    Args:
        depth_m: (H, W) float metres, or None.
        shape: (H, W) of the output (the colour image's).
        depth_range_m: (near, far) metres.
    """
    h, w = shape
    if depth_m is None:
        return np.zeros((h, w, 3), np.uint8)
    d = np.asarray(depth_m, dtype=np.float64)
    if d.shape != (h, w):
        raise InputError(f"depth {d.shape} and colour {shape} images differ in size")
    near, far = depth_range_m
    valid = np.isfinite(d) & (d > 0)
    t = np.clip((np.where(valid, d, near) - near) / (far - near), 0.0, 1.0)
    jet = cv2.applyColorMap((t * 255).astype(np.uint8), cv2.COLORMAP_JET)[..., ::-1]
    jet = np.ascontiguousarray(jet)
    jet[~valid] = 0
    return jet


def input_array(
    color: np.ndarray, depth_m: np.ndarray | None, config: MaskRCNNConfig
) -> np.ndarray:
    """The (C, H, W) float32 array the model takes: RGB in [0, 1], then (with ``use_depth``)
    the depth colormap in [0, 1]."""
    planes = [np.asarray(color, np.uint8)]
    if config.use_depth:
        planes.append(depth_jet(depth_m, color.shape[:2], config.depth_range_m))
    x = np.concatenate(planes, axis=2).transpose(2, 0, 1).astype(np.float32)
    return np.ascontiguousarray(x / np.float32(255.0))


def model_input(color: np.ndarray, depth_m: np.ndarray | None, config: MaskRCNNConfig):
    """:func:`input_array` as a torch tensor."""
    import torch

    return torch.from_numpy(input_array(color, depth_m, config))


def detections_to_instances(
    scores: np.ndarray,
    masks: np.ndarray,
    score_threshold: float,
    mask_threshold: float,
    label: str,
) -> list[Instance]:
    """Instances, by descending score, of the network's (N,) scores and (N, 1, H, W) mask
    probabilities: those scoring at least ``score_threshold``, masks cut at ``mask_threshold``
    (empty ones dropped)."""
    keep = np.asarray(scores) >= score_threshold
    found = [
        Instance.from_mask(m, float(s), label=label)
        for m, s in zip(
            np.asarray(masks)[keep, 0] > mask_threshold, np.asarray(scores)[keep], strict=True
        )
        if m.any()
    ]
    found.sort(key=lambda inst: -inst.score)
    return found


def _trunk(name: str, weights: str | None):
    """A torchvision ResNet trunk (stages 1-4) and its per-stage channels."""
    import torchvision
    from torch import nn
    from torchvision.ops import misc

    ctor = getattr(torchvision.models, name)
    if weights is None:
        net = ctor(weights=None, norm_layer=lambda c: nn.GroupNorm(32, c))
    else:
        enum = torchvision.models.get_model_weights(name)
        try:
            chosen = enum.DEFAULT if weights == "DEFAULT" else enum[weights]
        except KeyError as exc:
            raise InputError(f"{name} has no weights {weights!r}; try 'DEFAULT'") from exc
        try:
            net = ctor(weights=chosen, norm_layer=misc.FrozenBatchNorm2d)
        except OSError as exc:  # no connection, a proxy, a full disk
            raise InputError(
                f"could not get torchvision's {chosen} weights ({exc}); without internet, "
                "train from scratch (no --pretrained) or put the file in torch's hub cache"
            ) from exc
    body = torchvision.models._utils.IntermediateLayerGetter(
        net, return_layers={f"layer{k}": str(k - 1) for k in range(1, 5)}
    )
    c = _TRUNK_CHANNELS[name]
    return body, [c, 2 * c, 4 * c, 8 * c]


def _fusion_backbone(config: MaskRCNNConfig, weights: str | None):
    """The two-trunk feature-fusion backbone with its feature pyramid (``out_channels`` set)."""
    import torch
    from torch import nn
    from torchvision.ops import FeaturePyramidNetwork
    from torchvision.ops.feature_pyramid_network import LastLevelMaxPool

    class FusionBackbone(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.rgb, chans = _trunk(config.backbone, weights)
            self.depth = _trunk(config.backbone, weights)[0] if config.use_depth else None
            self.fuse = (
                nn.ModuleList(nn.Conv2d(2 * c, c, 1) for c in chans) if config.use_depth else None
            )
            self.fpn = FeaturePyramidNetwork(chans, config.fpn_channels, LastLevelMaxPool())
            self.out_channels = config.fpn_channels

        def forward(self, x: torch.Tensor):
            feats = self.rgb(x[:, :3])
            if self.depth is not None:
                dfeats = self.depth(x[:, 3:6])
                feats = OrderedDict(
                    (k, torch.relu(f(torch.cat([feats[k], dfeats[k]], dim=1))))
                    for k, f in zip(feats, self.fuse, strict=True)
                )
            return self.fpn(feats)

    return FusionBackbone()


def build_model(config: MaskRCNNConfig | None = None, *, weights_backbone: str | None = None):
    """A torchvision ``MaskRCNN`` with the RGB-D fusion backbone, two classes (background,
    fruit).

    Args:
        config: the architecture.
        weights_backbone: None (from scratch, no download) or a torchvision weights name for
            the trunks ("DEFAULT": ImageNet).
    """
    from torchvision.models.detection import MaskRCNN
    from torchvision.models.detection.anchor_utils import AnchorGenerator
    from torchvision.models.detection.faster_rcnn import FastRCNNPredictor, TwoMLPHead
    from torchvision.models.detection.mask_rcnn import MaskRCNNHeads, MaskRCNNPredictor

    cfg = config or MaskRCNNConfig()
    n = 6 if cfg.use_depth else 3
    anchors = AnchorGenerator(
        sizes=tuple((s,) for s in cfg.anchor_sizes), aspect_ratios=((0.5, 1.0, 2.0),) * 5
    )
    fpn, mc, bf = cfg.fpn_channels, cfg.mask_head_channels, cfg.box_head_features
    return MaskRCNN(
        _fusion_backbone(cfg, weights_backbone),
        num_classes=None,  # given by the predictors below
        box_head=TwoMLPHead(fpn * 7 * 7, bf),
        box_predictor=FastRCNNPredictor(bf, 2),
        mask_head=MaskRCNNHeads(fpn, (mc,) * 4, 1),
        mask_predictor=MaskRCNNPredictor(mc, mc, 2),
        # Placeholders: native_scale() sets the transform's sizes so that images keep theirs.
        min_size=512,
        max_size=1333,
        image_mean=[0.485, 0.456, 0.406, 0.5, 0.5, 0.5][:n],
        image_std=[0.229, 0.224, 0.225, 0.25, 0.25, 0.25][:n],
        rpn_anchor_generator=anchors,
        rpn_pre_nms_top_n_train=1000,
        rpn_post_nms_top_n_train=500,
        rpn_pre_nms_top_n_test=500,
        rpn_post_nms_top_n_test=300,
        box_batch_size_per_image=256,
        box_detections_per_img=150,
    )


def native_scale(model, height: int, width: int) -> None:
    """Make ``model``'s transform keep (height, width) images at their own scale (torchvision's
    Mask R-CNN otherwise resizes every image to a fixed short side)."""
    model.transform.min_size = (int(min(height, width)),)
    model.transform.max_size = int(max(height, width))


def load_checkpoint(path: str | Path, ckpt: dict | None = None):
    """``(model in eval mode, config, checkpoint dict)`` of a file written by
    :func:`pomona.segment2d.train.train_maskrcnn`; InputError for a missing or foreign file.
    ``ckpt``: the file's contents already read (``torch.load``), not read again."""
    import torch

    p = Path(path)
    if ckpt is None and not p.is_file():
        raise InputError(f"Mask R-CNN weights {p} not found (train a model with `pomona train`)")
    try:
        ckpt = torch.load(p, map_location="cpu", weights_only=True) if ckpt is None else ckpt
    except Exception as exc:  # a truncated or foreign file: torch raises many kinds
        raise InputError(f"{p} is not a readable pomona Mask R-CNN checkpoint: {exc}") from exc
    if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT:
        raise InputError(f"{p} is not a pomona Mask R-CNN checkpoint")
    cfg = MaskRCNNConfig.from_dict(ckpt["config"])
    model = build_model(cfg)
    try:
        model.load_state_dict(ckpt["model"])
    except RuntimeError as exc:
        raise InputError(f"{p}: weights do not fit the saved architecture: {exc}") from exc
    model.eval()
    return model, cfg, ckpt


_LOADED: dict[tuple, tuple] = {}


def file_key(path: Path) -> tuple:
    """What identifies a model file's contents for a per-process cache: its resolved path,
    modification time and size (OSError if it cannot be read)."""
    st = path.stat()
    return (str(path.resolve()), st.st_mtime_ns, st.st_size)


def check_thresholds(score_threshold: float, mask_threshold: float) -> None:
    """InputError unless 0 <= score_threshold <= 1 and 0 < mask_threshold < 1."""
    if not 0 <= score_threshold <= 1 or not 0 < mask_threshold < 1:
        raise InputError("score_threshold must lie in [0, 1] and mask_threshold in (0, 1)")


def _cached_model(path: Path):
    """(model, config) of a checkpoint, loaded once per process while the file is unchanged (a
    sequence makes one segmenter per frame)."""
    try:
        key = file_key(path)
    except OSError:
        return load_checkpoint(path)[:2]  # raises its error for a missing file
    if key not in _LOADED:
        model, cfg, _ = load_checkpoint(path)
        _LOADED.clear()  # one model at a time
        _LOADED[key] = (model, cfg)
    return _LOADED[key]


class MaskRCNNSegmenter:
    """Fruit instances from a trained RGB-D Mask R-CNN checkpoint (:class:`Segmenter`).

    Args:
        weights: the checkpoint file (``pomona train``'s ``OUT/model.pt``).
        score_threshold: least detection score kept.
        mask_threshold: mask probability above which a pixel is the fruit's.
        threads: torch CPU threads (None: torch's default).
    """

    # Masks are what the network saw of each fruit: growth into pieces behind leaves may add to
    # them (as for the colour segmenter).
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
        torch = require("torch", "train", what="the maskrcnn segmenter")
        if threads is not None:
            torch.set_num_threads(int(threads))
        self.model, self.config = _cached_model(Path(weights))
        self.score_threshold = float(score_threshold)
        self.mask_threshold = float(mask_threshold)

    def segment(self, color: np.ndarray, depth_m: np.ndarray | None = None) -> list[Instance]:
        """Instances by descending score (see :class:`pomona.segment2d.Segmenter`)."""
        import torch

        color, depth = check_inputs(color, depth_m)
        x = model_input(color, depth, self.config)
        native_scale(self.model, *color.shape[:2])
        with torch.inference_mode():
            out = self.model([x])[0]
        return detections_to_instances(
            out["scores"].numpy(),
            out["masks"].numpy(),
            self.score_threshold,
            self.mask_threshold,
            self.config.label,
        )


def learned_segmenter(weights: str | Path, **options):
    """The Mask R-CNN segmenter of a model file: a ``.onnx`` export runs on onnxruntime
    (:class:`pomona.segment2d.maskrcnn_onnx.OnnxMaskRCNNSegmenter`, no torch needed), anything
    else is a torch checkpoint (:class:`MaskRCNNSegmenter`). ``options`` as theirs."""
    if Path(weights).suffix.lower() == ".onnx":
        from pomona.segment2d.maskrcnn_onnx import OnnxMaskRCNNSegmenter

        return OnnxMaskRCNNSegmenter(weights, **options)
    return MaskRCNNSegmenter(weights, **options)


register_segmenter("maskrcnn", learned_segmenter)


class CombinedSegmenter:
    """The colour segmenter's instances and the Mask R-CNN's that overlap none of them
    (:class:`Segmenter`): the colour masks follow the fruit's colour edges to the pixel, the
    network finds the fruits colour misses (in shade, in pieces between leaves, merged with a
    neighbour).

    Args:
        weights: the Mask R-CNN checkpoint or ONNX export (:func:`learned_segmenter`).
        iou: a network instance whose mask IoU with a colour instance reaches this is the same
            fruit and is left out.
        rng: seeds the colour segmenter's K-means.
        score_threshold, threads: of the Mask R-CNN (:class:`MaskRCNNSegmenter`).
        **color_options: options of the colour segmenter.
    """

    complete_masks = False

    def __init__(
        self,
        weights: str | Path,
        *,
        iou: float = 0.5,
        rng=0,
        score_threshold: float = 0.5,
        threads: int | None = None,
        **color_options,
    ) -> None:
        from pomona.segment2d.color import ColorSegmenter

        if not 0 < iou <= 1:
            raise InputError(f"iou must lie in (0, 1], got {iou}")
        self.iou = float(iou)
        self.color = ColorSegmenter(rng=rng, **color_options)
        self.learned = learned_segmenter(weights, score_threshold=score_threshold, threads=threads)

    def segment(self, color: np.ndarray, depth_m: np.ndarray | None = None) -> list[Instance]:
        """Instances by descending score."""
        found = self.color.segment(color, depth_m)
        kept = list(found)
        for inst in self.learned.segment(color, depth_m):
            if all(
                np.count_nonzero(inst.mask & c.mask)
                < self.iou * np.count_nonzero(inst.mask | c.mask)
                for c in found
            ):
                kept.append(inst)
        kept.sort(key=lambda inst: -inst.score)
        return kept


register_segmenter("color+maskrcnn", CombinedSegmenter)
