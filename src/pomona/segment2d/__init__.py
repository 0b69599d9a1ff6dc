"""2D fruit instances from a colour (+ depth) image: the :class:`Segmenter` protocol, segmenters."""

from pomona.segment2d.base import (
    Instance,
    Segmenter,
    available_segmenters,
    check_inputs,
    make_segmenter,
    mask_covers,
    masks_complete,
    register_segmenter,
)
from pomona.segment2d.color import ColorSegmenter, ColorSegmenterConfig, fruit_chromaticity

__all__ = [
    "ColorSegmenter",
    "ColorSegmenterConfig",
    "Instance",
    "Segmenter",
    "available_segmenters",
    "check_inputs",
    "fruit_chromaticity",
    "make_segmenter",
    "mask_covers",
    "masks_complete",
    "register_segmenter",
]
