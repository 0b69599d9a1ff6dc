"""A fruit instance kept as the crop of its box: a video's keyframes hold thousands of them.

At 1920x1080 a full-frame bool mask is 2 MB, and 120 keyframes of a tree hold about 2000 fruit
instances: 4 GB for one copy of the masks. :class:`CropInstance` keeps only the box's pixels and
gives the full-frame :attr:`~CropInstance.mask` on demand, so the video road's stages (which
read ``instance.mask``, ``box_xyxy``, ``score``, ``label`` and ``area``, as of
:class:`pomona.segment2d.Instance`) take it in its place. :class:`ColorPatches` keeps a
keyframe's colour the same way: only round its instances' boxes (what the outline stage's edge
snap reads), not the whole frame per view.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

from pomona.errors import InputError
from pomona.segment2d import Instance, mask_covers

__all__ = ["ColorPatches", "CropInstance"]


@dataclass(frozen=True, eq=False)
class CropInstance:
    """One fruit found in an image, stored as the crop of its box.

    Attributes:
        crop: (h, w) bool, the mask within its box (rows ``y0 .. y0 + h - 1``, columns
            ``x0 .. x0 + w - 1`` of the image).
        origin: ``(y0, x0)`` pixels, the box's top-left corner.
        shape: ``(H, W)`` pixels, the image's size.
        score: confidence in [0, 1].
        label: class name.
    """

    crop: np.ndarray
    origin: tuple[int, int]
    shape: tuple[int, int]
    score: float
    label: str = "fruit"

    @classmethod
    def from_mask(cls, mask: np.ndarray, score: float, label: str = "fruit") -> CropInstance:
        """The instance of ``mask`` ((H, W) bool, not empty), cropped to its tight box."""
        inst = Instance.from_mask(mask, score, label)  # the box; an empty mask raises
        x0, y0, x1, y1 = (int(v) for v in inst.box_xyxy)
        crop = inst.mask[y0:y1, x0:x1].copy()
        return cls(crop, (y0, x0), inst.mask.shape, float(inst.score), label)

    @classmethod
    def from_crop(
        cls,
        crop: np.ndarray,
        origin: tuple[int, int],
        shape: tuple[int, int],
        score: float,
        label: str = "fruit",
    ) -> CropInstance:
        """The instance whose mask is ``crop`` ((h, w) bool, not empty) placed at ``origin``
        ``(y0, x0)`` in an image of ``shape`` ``(H, W)``, cropped to its tight box (as
        :meth:`from_mask` of that full-frame mask, without making it)."""
        rows = np.flatnonzero(crop.any(axis=1))
        cols = np.flatnonzero(crop.any(axis=0))
        if rows.size == 0:
            raise InputError("CropInstance.from_crop: the crop is empty")
        y0, x0 = rows[0], cols[0]
        tight = crop[y0 : rows[-1] + 1, x0 : cols[-1] + 1].copy()
        oy, ox = origin
        return cls(tight, (int(oy + y0), int(ox + x0)), tuple(shape), float(score), label)

    @property
    def mask(self) -> np.ndarray:
        """(H, W) bool, the full-frame mask (made anew at each call)."""
        full = np.zeros(self.shape, dtype=bool)
        y0, x0 = self.origin
        full[y0 : y0 + self.crop.shape[0], x0 : x0 + self.crop.shape[1]] = self.crop
        return full

    def covers(self, uv: np.ndarray) -> np.ndarray:
        """(N,) bool: whether each of the (N, 2) integer pixels ``(u, v)`` of the image lies in
        the mask (pixels outside the image lie in no mask)."""
        return mask_covers(self.crop, self.origin, uv)

    @property
    def box_xyxy(self) -> np.ndarray:
        """(4,) float64 ``(x0, y0, x1, y1)``, inclusive-exclusive, as ``Instance.box_xyxy``."""
        y0, x0 = self.origin
        h, w = self.crop.shape
        return np.array([x0, y0, x0 + w, y0 + h], dtype=np.float64)

    @cached_property
    def area(self) -> int:
        """Number of mask pixels."""
        return int(np.count_nonzero(self.crop))


@dataclass(frozen=True, eq=False)
class ColorPatches:
    """A keyframe's colour kept only round its fruit instances' boxes.

    Attributes:
        patches: ``((y0, x0, rgb), ...)``: each (h, w, 3) uint8 RGB patch and its top-left
            corner, pixels of the image.
        shape: ``(H, W)`` pixels, the image's size.
        pad: pixels kept round each box.
    """

    patches: tuple[tuple[int, int, np.ndarray], ...]
    shape: tuple[int, int]
    pad: int

    @classmethod
    def around(cls, image: np.ndarray, instances, pad: int) -> ColorPatches:
        """The patches of ``image`` ((H, W, 3) uint8 RGB) round the boxes of ``instances``
        (anything with ``box_xyxy``, as :class:`CropInstance`), ``pad`` pixels wider each side
        (within the image)."""
        img = np.asarray(image)
        if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
            raise InputError(
                f"ColorPatches: image must be (H, W, 3) uint8 RGB, got {img.shape} {img.dtype}"
            )
        if pad < 0:
            raise InputError(f"ColorPatches: pad must be >= 0, got {pad}")
        h, w = img.shape[:2]
        out = []
        for inst in instances:
            x0, y0, x1, y1 = (int(v) for v in inst.box_xyxy)
            y0, x0 = max(y0 - pad, 0), max(x0 - pad, 0)
            y1, x1 = min(y1 + pad, h), min(x1 + pad, w)
            if y0 < y1 and x0 < x1:
                out.append((y0, x0, img[y0:y1, x0:x1].copy()))
        return cls(tuple(out), (h, w), int(pad))

    def window(self, y0: int, x0: int, y1: int, x1: int) -> np.ndarray:
        """(y1 - y0, x1 - x0, 3) uint8 RGB of the image's rows ``y0 .. y1 - 1`` and columns
        ``x0 .. x1 - 1`` where a patch kept them, 0 elsewhere."""
        out = np.zeros((max(y1 - y0, 0), max(x1 - x0, 0), 3), np.uint8)
        for py, px, rgb in self.patches:
            ay, ax = max(py, y0), max(px, x0)
            by, bx = min(py + rgb.shape[0], y1), min(px + rgb.shape[1], x1)
            if ay < by and ax < bx:
                out[ay - y0 : by - y0, ax - x0 : bx - x0] = rgb[
                    ay - py : by - py, ax - px : bx - px
                ]
        return out

    @property
    def nbytes(self) -> int:
        """Bytes of colour kept."""
        return sum(rgb.nbytes for _, _, rgb in self.patches)
