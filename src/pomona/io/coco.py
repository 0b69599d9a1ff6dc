"""COCO instances JSON (what labelling tools export): masks as RLE or polygons, pure numpy + OpenCV.

RLE follows pycocotools: runs over the mask in column-major (Fortran) order, starting with a run of
zeros; ``counts`` is either a list of ints (uncompressed) or pycocotools' compressed string (LEB128-
like, 6 bits per character, offsets from the run two back). Both are read; compressed is written.
Boxes are ``[x, y, w, h]`` in pixel-edge coordinates (pixel ``u`` spans ``[u, u + 1)``).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from pomona.errors import InputError
from pomona.io.atomic import write_json_atomic

# pomona's categories: one supercategory "fruit".
CATEGORIES: tuple[dict, ...] = (
    {"id": 1, "name": "apple", "supercategory": "fruit"},
    {"id": 2, "name": "pomegranate", "supercategory": "fruit"},
)
CATEGORY_IDS = {c["name"]: c["id"] for c in CATEGORIES}


# --- RLE -----------------------------------------------------------------------------------------
def mask_to_rle_counts(mask: np.ndarray) -> list[int]:
    """Uncompressed COCO RLE counts of an (H, W) bool mask (column-major, zeros first).

    Only the mask's bounding box is scanned: a fruit's mask is a small part of its frame."""
    m = np.asarray(mask, dtype=bool)
    if m.ndim != 2:
        raise InputError(f"mask must be 2D, got shape {m.shape}")
    h = m.shape[0]
    if m.size == 0:
        return [0]
    rows = np.flatnonzero(m.any(axis=1))
    if rows.size == 0:
        return [m.size]
    cols = np.flatnonzero(m.any(axis=0))
    y0, y1, x0, x1 = rows[0], rows[-1] + 1, cols[0], cols[-1] + 1
    hc = y1 - y0
    # The box's columns, each followed (unless the box is the mask's full height) by one zero
    # that stands for the gap of h - hc zeros (below the box in this column, above it in the
    # next) before the next column's part.
    step = hc + (1 if hc < h else 0)
    padded = np.zeros((step, x1 - x0), np.int8)
    padded[:hc] = m[y0:y1, x0:x1]
    flat = np.concatenate([padded.ravel(order="F"), [0]])  # and what follows the box
    k = np.flatnonzero(np.diff(flat)) + 1  # changes, as indices into ``flat``
    # ... as indices into the whole column-major mask (the box may end where the mask does).
    change = (x0 + k // step) * h + y0 + k % step
    change = change[change < m.size]
    if flat[0]:
        change = np.concatenate([[x0 * h + y0], change])
    bounds = np.concatenate([[0], change, [m.size]])
    runs = np.diff(bounds)
    if runs[0] == 0:  # the first pixel is the mask's: counts start with a run of 0 zeros
        runs = runs[1:]
        return [0, *(int(r) for r in runs)]
    return [int(r) for r in runs]


def rle_counts_to_string(counts: list[int]) -> str:
    """pycocotools' compressed RLE string of uncompressed ``counts``."""
    out = []
    for i, x0 in enumerate(counts):
        x = int(x0)
        if i > 2:
            x -= int(counts[i - 2])
        more = True
        while more:
            c = x & 0x1F
            x >>= 5
            more = (x != -1) if (c & 0x10) else (x != 0)
            if more:
                c |= 0x20
            out.append(chr(c + 48))
    return "".join(out)


def rle_string_to_counts(s: str) -> list[int]:
    """Uncompressed counts of pycocotools' compressed RLE string."""
    counts: list[int] = []
    p = 0
    n = len(s)
    while p < n:
        x = 0
        k = 0
        more = True
        while more:
            if p >= n:
                raise InputError("COCO RLE string is truncated")
            c = ord(s[p]) - 48
            if not 0 <= c < 64:
                raise InputError(f"COCO RLE string has an invalid character {s[p]!r}")
            x |= (c & 0x1F) << (5 * k)
            more = bool(c & 0x20)
            p += 1
            k += 1
            if not more and (c & 0x10):
                x |= -1 << (5 * k)
        if len(counts) > 2:
            x += counts[-2]
        counts.append(x)
    return counts


def encode_rle(mask: np.ndarray) -> dict:
    """COCO RLE dict ``{"size": [H, W], "counts": str}`` (compressed) of an (H, W) bool mask."""
    m = np.asarray(mask, dtype=bool)
    return {
        "size": [int(m.shape[0]), int(m.shape[1])],
        "counts": rle_counts_to_string(mask_to_rle_counts(m)),
    }


def decode_rle(rle: dict) -> np.ndarray:
    """(H, W) bool mask of a COCO RLE dict (compressed string or uncompressed list counts)."""
    try:
        h, w = (int(v) for v in rle["size"])
        counts = rle["counts"]
    except (KeyError, TypeError, ValueError) as exc:
        raise InputError(f"COCO RLE needs 'size' [H, W] and 'counts': {exc}") from exc
    if isinstance(counts, bytes):
        counts = counts.decode("ascii")
    if isinstance(counts, str):
        counts = rle_string_to_counts(counts)
    counts = np.asarray(counts, dtype=np.int64)
    if np.any(counts < 0) or counts.sum() != h * w:
        raise InputError(
            f"COCO RLE counts sum to {int(counts.sum())} but the mask has {h}x{w} = {h * w} pixels"
        )
    vals = np.zeros(len(counts), np.uint8)
    vals[1::2] = 1
    flat = np.repeat(vals, counts)
    return flat.reshape((w, h)).T.astype(bool)


# --- polygons -------------------------------------------------------------------------------------
def mask_to_polygons(mask: np.ndarray, min_points: int = 3) -> list[list[float]]:
    """Outer contours of a mask as COCO polygons ``[x0, y0, x1, y1, ...]`` (pixel-edge
    coordinates)."""
    m = np.asarray(mask, dtype=np.uint8)
    contours, _ = cv2.findContours(m, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    polys = []
    for c in contours:
        c = c.reshape(-1, 2).astype(float)
        if len(c) < min_points:
            # A one- or two-pixel blob: use its pixel squares' outline.
            x0, y0 = c.min(0)
            x1, y1 = c.max(0) + 1
            c = np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]], float)
            polys.append(c.ravel().tolist())
            continue
        # Contours run through pixel centres; shift to pixel-edge coordinates (centre + 0.5).
        polys.append((c + 0.5).ravel().tolist())
    return polys


def polygons_to_mask(polys: list[list[float]], height: int, width: int) -> np.ndarray:
    """(H, W) bool mask of COCO polygons (pixel-edge coordinates)."""
    m = np.zeros((height, width), np.uint8)
    for p in polys:
        a = np.asarray(p, dtype=float).reshape(-1, 2)
        if len(a) < 3:
            raise InputError(f"COCO polygon needs at least 3 points, got {len(a)}")
        pts = np.round((a - 0.5) * 16).astype(np.int32)
        cv2.fillPoly(m, [pts], 1, lineType=cv2.LINE_8, shift=4)
    return m.astype(bool)


def ellipse_in_box(bbox_xywh, height: int, width: int) -> np.ndarray:
    """(H, W) bool mask of the ellipse inscribed in a COCO box ``[x, y, w, h]`` (pixel-edge
    coordinates): the stand-in mask of a round fruit labelled with a box only. Pixels whose
    centres fall inside the ellipse; at least the box's centre pixel for a box under a pixel."""
    x, y, w, h = (float(v) for v in bbox_xywh)
    m = np.zeros((height, width), bool)
    if not (w > 0 and h > 0):
        return m
    u0, u1 = max(int(np.floor(x)), 0), min(int(np.ceil(x + w)), width)
    v0, v1 = max(int(np.floor(y)), 0), min(int(np.ceil(y + h)), height)
    if u0 >= u1 or v0 >= v1:
        return m
    vv, uu = np.mgrid[v0:v1, u0:u1] + 0.5
    inside = ((uu - (x + w / 2)) / (w / 2)) ** 2 + ((vv - (y + h / 2)) / (h / 2)) ** 2 <= 1.0
    m[v0:v1, u0:u1] = inside
    if not inside.any():
        cu = min(max(int(x + w / 2), 0), width - 1)
        cv = min(max(int(y + h / 2), 0), height - 1)
        m[cv, cu] = True
    return m


def mask_bbox_xywh(mask: np.ndarray) -> list[int]:
    vv, uu = np.nonzero(mask)
    if len(uu) == 0:
        return [0, 0, 0, 0]
    return [
        int(uu.min()),
        int(vv.min()),
        int(uu.max() - uu.min() + 1),
        int(vv.max() - vv.min() + 1),
    ]


# --- documents ------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class CocoAnnotation:
    """One instance: ``mask`` (H, W) bool, ``category`` name, ``bbox_xywh``, ``area`` (pixels)."""

    id: int
    image_id: int
    category: str
    mask: np.ndarray
    bbox_xywh: tuple[float, float, float, float]
    area: float
    attributes: dict


@dataclass(frozen=True, eq=False)
class CocoImage:
    id: int
    file_name: str
    width: int
    height: int


def coco_document(
    images: list[CocoImage],
    annotations: list[tuple[int, str, np.ndarray, dict]],
    *,
    segmentation: str = "rle",
    categories: tuple[dict, ...] = CATEGORIES,
) -> dict:
    """A COCO instances document.

    Args:
        images: the images.
        annotations: ``(image_id, category name, (H, W) bool mask, extra attributes)`` per instance
            (the attributes go to the annotation's ``"attributes"``, as CVAT exports them).
        segmentation: "rle" (exact, compressed) or "polygon" (outer contours).
    """
    if segmentation not in ("rle", "polygon"):
        raise InputError(f"segmentation must be 'rle' or 'polygon', got '{segmentation}'")
    cat_ids = {c["name"]: c["id"] for c in categories}
    anns = []
    for k, (image_id, cat, mask, attrs) in enumerate(annotations, start=1):
        if cat not in cat_ids:
            raise InputError(f"unknown COCO category '{cat}'; known: {', '.join(cat_ids)}")
        seg = encode_rle(mask) if segmentation == "rle" else mask_to_polygons(mask)
        anns.append(
            {
                "id": k,
                "image_id": int(image_id),
                "category_id": cat_ids[cat],
                "segmentation": seg,
                "area": float(np.count_nonzero(mask)),
                "bbox": [float(v) for v in mask_bbox_xywh(mask)],
                "iscrowd": 0,
                "attributes": dict(attrs),
            }
        )
    return {
        "info": {"description": "pomona synthetic orchard frames"},
        "images": [
            {"id": im.id, "file_name": im.file_name, "width": im.width, "height": im.height}
            for im in images
        ],
        "annotations": anns,
        "categories": [dict(c) for c in categories],
    }


def write_coco(path: str | Path, document: dict) -> None:
    write_json_atomic(path, document)


def read_coco(path: str | Path) -> tuple[list[CocoImage], list[CocoAnnotation]]:
    """Images and annotations (masks decoded) of a COCO instances JSON file."""
    path = Path(path)
    try:
        doc = json.loads(path.read_text())
    except FileNotFoundError:
        raise InputError(f"COCO file {path} does not exist") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise InputError(f"cannot read COCO file {path}: {exc}") from exc
    if not isinstance(doc, dict) or not all(
        k in doc for k in ("images", "annotations", "categories")
    ):
        raise InputError(f"COCO file {path} needs 'images', 'annotations' and 'categories'")
    try:
        cats = {int(c["id"]): str(c["name"]) for c in doc["categories"]}
        images = [
            CocoImage(int(i["id"]), str(i["file_name"]), int(i["width"]), int(i["height"]))
            for i in doc["images"]
        ]
    except (KeyError, TypeError, ValueError) as exc:
        raise InputError(f"COCO file {path}: bad image or category entry: {exc}") from exc
    by_id = {im.id: im for im in images}
    anns = []
    for a in doc["annotations"]:
        try:
            im = by_id[int(a["image_id"])]
            cat = cats[int(a["category_id"])]
            seg = a["segmentation"]
        except (KeyError, TypeError, ValueError) as exc:
            raise InputError(
                f"COCO file {path}: annotation {a.get('id')} is malformed: {exc}"
            ) from exc
        if isinstance(seg, dict):
            mask = decode_rle(seg)
            if mask.shape != (im.height, im.width):
                raise InputError(
                    f"COCO file {path}: annotation {a.get('id')} mask is "
                    f"{mask.shape[1]}x{mask.shape[0]}"
                    f" but image {im.id} is {im.width}x{im.height}"
                )
        else:
            mask = polygons_to_mask(seg, im.height, im.width)
        bbox = tuple(float(v) for v in a.get("bbox", mask_bbox_xywh(mask)))
        anns.append(
            CocoAnnotation(
                id=int(a.get("id", len(anns) + 1)),
                image_id=im.id,
                category=cat,
                mask=mask,
                bbox_xywh=bbox,
                area=float(a.get("area", mask.sum())),
                attributes=dict(a.get("attributes", {})),
            )
        )
    return images, anns
