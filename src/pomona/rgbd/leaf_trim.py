"""Leaf pixels taken out of a fruit's mask, by colour: where the mask is leaf green.

A field segmenter's mask takes in the leaf in front of a fruit or a leaf bit beside it; its
outline then bulges over the leaf and the fruit is read large. A red, orange or yellow fruit is
almost never leaf green: on the field frames about 2 % of fruit pixels have a* below -8 (scattered
specks on a yellow flank), 70 % of leaf and background pixels do. :func:`trim_green` takes out of
the mask the green regions (a*, smoothed over 3x3 pixels of the mask, below ``-green_a``, opened so that
specks stay), keeps the largest piece that is left with its holes filled, and returns the pixels
taken out so that the outline treats their edge as hidden, not as the fruit's limb. A mask mostly
green (a green fruit, a leaf) is left as it is.
"""

from __future__ import annotations

import cv2
import numpy as np
from scipy import ndimage

__all__ = ["trim_green"]

_KEEP_AT_LEAST = 0.5  # a trim that would leave less of the mask is no trim (a green fruit)


def trim_green(
    mask: np.ndarray, color: np.ndarray, green_a: float
) -> tuple[np.ndarray, np.ndarray]:
    """(the mask less its leaf-green regions, the pixels taken out) of the (h, w) bool ``mask``
    in the (h, w, 3) uint8 RGB ``color``; ``green_a``: a pixel is green where its a* (CIE,
    smoothed 3x3) is under ``-green_a``. Unchanged (and nothing taken) where under half the mask
    would be left."""
    none = np.zeros_like(mask, dtype=bool)
    if green_a <= 0 or not mask.any():
        return mask, none
    ys, xs = np.nonzero(mask)
    y0, x0 = max(int(ys.min()) - 2, 0), max(int(xs.min()) - 2, 0)
    y1, x1 = min(int(ys.max()) + 3, mask.shape[0]), min(int(xs.max()) + 3, mask.shape[1])
    kept = _kept(mask[y0:y1, x0:x1], color[y0:y1, x0:x1], green_a)
    if kept is None:
        return mask, none
    out = none.copy()
    out[y0:y1, x0:x1] = kept
    return out, mask & ~out


def _kept(mask: np.ndarray, color: np.ndarray, green_a: float) -> np.ndarray | None:
    """The part of ``mask`` :func:`trim_green` keeps, in the window given; None: no trim."""
    lab = cv2.cvtColor(np.ascontiguousarray(color, dtype=np.uint8), cv2.COLOR_RGB2Lab)
    # a*, smoothed over the mask's own pixels (the background beside its edge left out).
    inside = mask.astype(np.float32)
    a_sum = cv2.blur((lab[..., 1].astype(np.float32) - 128.0) * inside, (3, 3))
    a = a_sum / np.maximum(cv2.blur(inside, (3, 3)), 1e-6)
    green = ndimage.binary_opening(mask & (a < -green_a), structure=np.ones((3, 3), bool))
    if not green.any():
        return None
    lab_cc, n = ndimage.label(mask & ~green)
    if n == 0:
        return None
    sizes = np.bincount(lab_cc.ravel())[1:]
    kept = ndimage.binary_fill_holes(lab_cc == 1 + int(np.argmax(sizes))) & mask
    if np.count_nonzero(kept) < _KEEP_AT_LEAST * np.count_nonzero(mask):
        return None
    return kept
