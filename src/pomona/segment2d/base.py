"""The 2D segmenter interface: one :class:`Instance` per fruit found in a colour (+ depth) image.

Every segmenter (the colour K-means one, :mod:`pomona.segment2d.color`, and the learned RGB-D
Mask R-CNN, :mod:`pomona.segment2d.maskrcnn`) implements
:class:`Segmenter`; :func:`make_segmenter` builds one by name from a registry.
"""

from __future__ import annotations

import inspect
from collections.abc import Callable
from dataclasses import dataclass
from functools import cached_property
from typing import Protocol, runtime_checkable

import numpy as np

from pomona.errors import InputError

__all__ = [
    "Instance",
    "Segmenter",
    "available_segmenters",
    "check_inputs",
    "make_segmenter",
    "mask_covers",
    "masks_complete",
    "register_segmenter",
]


def mask_covers(mask: np.ndarray, origin: tuple[int, int], uv: np.ndarray) -> np.ndarray:
    """(N,) bool: whether each of the (N, 2) integer image pixels ``(u, v)`` lies in ``mask``,
    an (h, w) bool window of the image whose top-left pixel is ``origin`` ``(row, column)``
    (pixels outside the window lie in no mask)."""
    uv = np.asarray(uv, dtype=np.int64).reshape(-1, 2)
    h, w = mask.shape
    r, c = uv[:, 1] - origin[0], uv[:, 0] - origin[1]
    inside = (r >= 0) & (r < h) & (c >= 0) & (c < w)
    out = np.zeros(len(uv), dtype=bool)
    out[inside] = mask[r[inside], c[inside]]
    return out


@dataclass(frozen=True)
class Instance:
    """One fruit found in an image.

    Attributes:
        mask: (H, W) bool, the fruit's pixels.
        box_xyxy: (4,) float64 pixels ``(x0, y0, x1, y1)``, inclusive-exclusive: the mask's columns
            are ``x0 .. x1 - 1`` and its rows ``y0 .. y1 - 1`` (so width = ``x1 - x0``).
        score: confidence in [0, 1]; higher is surer. Comparable within one segmenter only.
        label: class name, e.g. ``"fruit"`` or ``"apple"``.
    """

    mask: np.ndarray
    box_xyxy: np.ndarray
    score: float
    label: str = "fruit"

    def __post_init__(self) -> None:
        mask = np.asarray(self.mask)
        if mask.ndim != 2 or mask.dtype != bool:
            raise InputError(
                f"Instance: mask must be an (H, W) bool array, got shape {mask.shape} "
                f"dtype {mask.dtype}"
            )
        box = np.asarray(self.box_xyxy, dtype=np.float64).reshape(-1)
        if box.shape != (4,) or not np.all(np.isfinite(box)):
            raise InputError(f"Instance: box_xyxy must be 4 finite numbers, got {self.box_xyxy!r}")
        if box[2] < box[0] or box[3] < box[1]:
            raise InputError(f"Instance: box_xyxy needs x1 >= x0 and y1 >= y0, got {box.tolist()}")
        score = float(self.score)
        if not 0.0 <= score <= 1.0:
            raise InputError(f"Instance: score must be in [0, 1], got {self.score}")
        object.__setattr__(self, "mask", mask)
        object.__setattr__(self, "box_xyxy", box)
        object.__setattr__(self, "score", score)
        object.__setattr__(self, "label", str(self.label))

    @classmethod
    def from_mask(cls, mask: np.ndarray, score: float, label: str = "fruit") -> Instance:
        """An instance whose box is the tight box of ``mask`` ((H, W) bool, not empty)."""
        mask = np.asarray(mask, dtype=bool)
        rows = np.flatnonzero(mask.any(axis=1))
        if rows.size == 0:
            raise InputError("Instance.from_mask: the mask is empty")
        cols = np.flatnonzero(mask.any(axis=0))
        box = np.array([cols[0], rows[0], cols[-1] + 1, rows[-1] + 1], dtype=np.float64)
        return cls(mask=mask, box_xyxy=box, score=score, label=label)

    @cached_property
    def area(self) -> int:
        """Number of mask pixels (counted once)."""
        return np.count_nonzero(self.mask)

    def covers(self, uv: np.ndarray) -> np.ndarray:
        """(N,) bool: whether each of the (N, 2) integer pixels ``(u, v)`` lies in the mask
        (pixels outside the image lie in no mask)."""
        return mask_covers(self.mask, (0, 0), uv)


@runtime_checkable
class Segmenter(Protocol):
    """Finds fruit instances in one image.

    A segmenter may also say, with a bool attribute ``complete_masks``, whether its masks cover
    all of each fruit's visible pixels (a learned segmenter's, true masks). The RGB-D road takes
    a missing attribute for False: a colour segmenter's masks stop where the colour does, and
    the road then lets them grow into pieces of their fruit beyond a leaf (see
    :func:`masks_complete`).
    """

    def segment(self, color: np.ndarray, depth_m: np.ndarray | None = None) -> list[Instance]:
        """Segment one image.

        Args:
            color: (H, W, 3) uint8 RGB image.
            depth_m: optional (H, W) float depth in metres registered to ``color``; 0 or NaN where
                unknown.

        Returns:
            The instances found, by descending score.
        """
        ...


def masks_complete(segmenter: object) -> bool:
    """Whether ``segmenter`` says its masks cover each fruit's whole visible area (its
    ``complete_masks`` attribute; False when it has none)."""
    return bool(getattr(segmenter, "complete_masks", False))


def check_inputs(color, depth_m=None) -> tuple[np.ndarray, np.ndarray | None]:
    """Validate a segmenter's inputs; return them as arrays (depth as float64, unknown = NaN).

    Raises:
        InputError: ``color`` is not (H, W, 3) uint8, or ``depth_m`` is not a finite-or-NaN (H, W)
            real array of the same size with no negative values.
    """
    color = np.asarray(color)
    if color.ndim != 3 or color.shape[2] != 3:
        raise InputError(
            f"segment: color must be an (H, W, 3) RGB image, got shape {color.shape}; "
            "convert grey or RGBA images to RGB first"
        )
    if color.dtype != np.uint8:
        raise InputError(
            f"segment: color must be uint8 (0..255), got dtype {color.dtype}; "
            "scale float images with (img * 255).round().astype(np.uint8)"
        )
    if color.shape[0] < 8 or color.shape[1] < 8:
        raise InputError(f"segment: image {color.shape[1]}x{color.shape[0]} is too small")
    if depth_m is None:
        return color, None
    depth = np.asarray(depth_m)
    if depth.shape != color.shape[:2]:
        raise InputError(
            f"segment: depth_m has shape {depth.shape} but color is {color.shape[:2]}; "
            "register the depth image to the colour image first"
        )
    if not (np.issubdtype(depth.dtype, np.floating) or np.issubdtype(depth.dtype, np.integer)):
        raise InputError(
            f"segment: depth_m must be a real array in metres, got dtype {depth.dtype}"
        )
    depth = depth.astype(np.float64)
    if np.any(np.isinf(depth)):
        raise InputError("segment: depth_m has infinite values; use 0 or NaN for unknown depth")
    if np.nanmin(depth, initial=0.0) < 0:
        raise InputError(
            "segment: depth_m has negative values; depth is metres in front of the camera"
        )
    depth = np.where(depth > 0, depth, np.nan)
    if np.nanmax(depth, initial=0.0) > 100.0:
        raise InputError(
            f"segment: depth_m reaches {np.nanmax(depth):.0f}; it must be metres "
            "(divide a millimetre depth image by 1000, or by the sensor's depth scale)"
        )
    return color, depth


_REGISTRY: dict[str, Callable[..., Segmenter]] = {}


def register_segmenter(name: str, factory: Callable[..., Segmenter]) -> None:
    """Make ``factory(**options)`` available as ``make_segmenter(name, **options)``."""
    _REGISTRY[name] = factory


def available_segmenters() -> list[str]:
    """Names :func:`make_segmenter` accepts."""
    _ensure_builtin()
    return sorted(_REGISTRY)


def _takes_rng(factory: Callable) -> bool:
    """Whether ``factory`` has a parameter named ``rng``."""
    try:
        return "rng" in inspect.signature(factory).parameters
    except (TypeError, ValueError):  # no signature (a builtin)
        return False


def _ensure_builtin() -> None:
    if "color" not in _REGISTRY:
        from pomona.segment2d import color  # noqa: F401 - registers "color"
    if "maskrcnn" not in _REGISTRY:
        # registers "maskrcnn" and "color+maskrcnn" (torch is imported when one is made)
        from pomona.segment2d import maskrcnn  # noqa: F401


def make_segmenter(name: str, *, seed: int | None = None, **options) -> Segmenter:
    """Build a segmenter by name.

    Args:
        name: ``"color"`` (L*a*b* K-means, :class:`pomona.segment2d.color.ColorSegmenter`) or a
            name registered with :func:`register_segmenter`.
        seed: seeds the segmenter's random parts where its factory takes an ``rng`` (the colour
            segmenter's K-means) and ``options`` give none; ignored by factories without one.
        **options: passed to the segmenter's factory (for ``"color"``: the fields of
            :class:`~pomona.segment2d.color.ColorSegmenterConfig`, or ``config=`` one, and ``rng``).

    Raises:
        InputError: unknown name or options.
    """
    _ensure_builtin()
    if name not in _REGISTRY:
        raise InputError(f"unknown segmenter {name!r}; available: {', '.join(sorted(_REGISTRY))}")
    factory = _REGISTRY[name]
    if seed is not None and "rng" not in options and _takes_rng(factory):
        options = {**options, "rng": seed}
    try:
        return factory(**options)
    except TypeError as exc:
        raise InputError(f"segmenter {name!r}: bad options {sorted(options)}: {exc}") from exc
