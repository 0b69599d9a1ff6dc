"""Colour segmenter on real orchard photographs (AppleBBCH81 validation split, boxes only).

Runs :class:`pomona.segment2d.ColorSegmenter` (or a trained Mask R-CNN, alone or added to the
colour instances) over the images, matches instance boxes to the
annotated apple boxes at IoU >= 0.5 and prints precision, recall, F1 (at the segmenter's own
``min_score``, and the best F1 along the ranking), all-point AP, overall and by COCO box size,
and the time per image.

    python benchmarks/bench_segment2d_real.py [--data PATH] [--images A:B] [--limit N] [--out PNG]
        [--set FIELD=VALUE ...] [--overlays DIR] [--segmenter maskrcnn|color+maskrcnn --weights M]

The data is read from ``../shared/data/applebbch81-val`` (beside the repository) unless --data says
otherwise; it is never copied into the repository.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from pomona.eval.detection import COCO_AREA_RANGES, detection_metrics, plot_pr_curve
from pomona.segment2d import ColorSegmenter, ColorSegmenterConfig

DEFAULT_DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "applebbch81-val"


def load_coco(data: Path) -> tuple[list[Path], list[np.ndarray]]:
    """Image paths and (M, 4) xyxy truth boxes per image, in the JSON's image order."""
    with open(data / "instances_val.json", encoding="utf-8") as fh:
        coco = json.load(fh)
    boxes: dict[int, list[list[float]]] = {im["id"]: [] for im in coco["images"]}
    for ann in coco["annotations"]:
        x, y, w, h = ann["bbox"]
        boxes[ann["image_id"]].append([x, y, x + w, y + h])
    paths = [data / "images" / im["file_name"] for im in coco["images"]]
    truths = [np.array(boxes[im["id"]], dtype=float).reshape(-1, 4) for im in coco["images"]]
    return paths, truths


def parse_overrides(items: list[str]) -> dict:
    """``FIELD=VALUE`` strings -> typed config overrides (by the dataclass field's type)."""
    types = {f.name: f.type for f in dataclasses.fields(ColorSegmenterConfig)}
    out = {}
    for item in items:
        key, _, val = item.partition("=")
        if key not in types:
            raise SystemExit(f"unknown config field {key!r}; known: {sorted(types)}")
        t = str(types[key])
        if t in ("bool", "<class 'bool'>"):
            out[key] = val.lower() in ("1", "true", "yes")
        elif t in ("int", "<class 'int'>"):
            out[key] = int(val)
        elif t in ("float", "<class 'float'>"):
            out[key] = float(val)
        else:
            out[key] = val
    return out


def draw_overlay(rgb: np.ndarray, instances, truth: np.ndarray) -> np.ndarray:
    """BGR picture: truth boxes cyan, instance masks tinted and boxes yellow with scores."""
    img = cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)
    tint = img.copy()
    for inst in instances:
        tint[inst.mask] = (255, 0, 255)
    img = cv2.addWeighted(img, 0.6, tint, 0.4, 0)
    for x0, y0, x1, y1 in truth.astype(int):
        cv2.rectangle(img, (x0, y0), (x1 - 1, y1 - 1), (255, 255, 0), 1)
    for inst in instances:
        x0, y0, x1, y1 = inst.box_xyxy.astype(int)
        cv2.rectangle(img, (x0, y0), (x1 - 1, y1 - 1), (0, 255, 255), 1)
        cv2.putText(img, f"{inst.score:.2f}", (x0, max(y0 - 2, 8)), 0, 0.35, (0, 255, 255), 1)
    return img


def run(seg, paths, truths, overlays: Path | None = None):
    """(boxes, scores, seconds) per image of segmenter ``seg``; overlays written when asked."""
    pred_boxes, pred_scores, times = [], [], []
    for path, truth in zip(paths, truths, strict=True):
        bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
        rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
        t0 = time.perf_counter()
        inst = seg.segment(rgb)
        times.append(time.perf_counter() - t0)
        pred_boxes.append(np.array([i.box_xyxy for i in inst]).reshape(-1, 4))
        pred_scores.append(np.array([i.score for i in inst]))
        if overlays is not None:
            cv2.imwrite(str(overlays / (path.stem + ".jpg")), draw_overlay(rgb, inst, truth))
    return pred_boxes, pred_scores, times


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=DEFAULT_DATA, help="applebbch81-val folder")
    ap.add_argument("--limit", type=int, default=0, help="first N images only (0: all)")
    ap.add_argument("--out", type=Path, default=None, help="PR curve PNG (default: a temp dir)")
    ap.add_argument("--set", action="append", default=[], help="config override FIELD=VALUE")
    ap.add_argument("--overlays", type=Path, default=None, help="write overlay JPEGs here")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument(
        "--segmenter",
        choices=["color", "maskrcnn", "color+maskrcnn"],
        default="color",
        help="which segmenter (the learned ones need --weights)",
    )
    ap.add_argument(
        "--weights",
        metavar="MODEL",
        default=None,
        help="a trained Mask R-CNN (`pomona train`'s model.pt or its .onnx export); the "
        "photographs have no depth: an RGB-D model sees a black depth colormap",
    )
    ap.add_argument(
        "--images",
        default=":",
        metavar="A:B",
        help="the images A..B-1 in the file's order (default all; train_real.py trains on :92, "
        "so measure its model on 92:)",
    )
    args = ap.parse_args(argv)

    if not (args.data / "instances_val.json").is_file():
        print(f"no data at {args.data} (instances_val.json missing); give --data")
        return 1
    paths, truths = load_coco(args.data)
    a, _, b = args.images.partition(":")
    chosen = slice(int(a) if a else None, int(b) if b else None)
    paths, truths = paths[chosen], truths[chosen]
    if args.limit > 0:
        paths, truths = paths[: args.limit], truths[: args.limit]
    color_options = parse_overrides(args.set)
    if args.segmenter == "color":
        seg = ColorSegmenter(rng=args.seed, **color_options)
        thr = seg.config.min_score
    else:
        if args.weights is None:
            print(f"--segmenter {args.segmenter} needs --weights MODEL")
            return 1
        from pomona.segment2d.maskrcnn import CombinedSegmenter, learned_segmenter

        # Keep low-scoring detections for the PR curve and AP; P/R/F1 at the usual 0.5.
        if args.segmenter == "maskrcnn":
            seg = learned_segmenter(args.weights, score_threshold=0.05)
        else:
            seg = CombinedSegmenter(
                args.weights, score_threshold=0.05, rng=args.seed, **color_options
            )
        thr = 0.5
    if args.overlays is not None:
        args.overlays.mkdir(parents=True, exist_ok=True)

    pred_boxes, pred_scores, times = run(seg, paths, truths, args.overlays)

    print(
        f"AppleBBCH81 val [{args.images}]: {len(paths)} images, "
        f"{sum(len(t) for t in truths)} apple boxes; segmenter {args.segmenter}"
    )
    config = seg.color.config if args.segmenter == "color+maskrcnn" else seg.config
    print(f"config: {dataclasses.asdict(config)}")
    print()
    header = (
        f"{'size':<8}{'truths':>7}{'dets':>6}{'P':>7}{'R':>7}{'F1':>7}"
        f"{'AP':>7}{'bestF1':>8}{'@score':>8}"
    )
    print(header)
    print("-" * len(header))
    results = {}
    for name in ("all", "small", "medium", "large"):
        m = detection_metrics(
            pred_boxes,
            pred_scores,
            truths,
            iou_threshold=0.5,
            score_threshold=thr,
            area_range=None if name == "all" else COCO_AREA_RANGES[name],
        )
        results[name] = m
        print(
            f"{name:<8}{m.n_true:>7}{m.tp + m.fp:>6}{m.precision:>7.3f}{m.recall:>7.3f}"
            f"{m.f1:>7.3f}{m.ap:>7.3f}{m.best_f1:>8.3f}{m.best_f1_threshold:>8.2f}"
        )
    t = np.array(times)
    print()
    print(
        f"time per image (640x640): mean {t.mean() * 1000:.0f} ms, median "
        f"{np.median(t) * 1000:.0f} ms, max {t.max() * 1000:.0f} ms"
    )
    if args.segmenter != "color":
        # The baseline on the same images, in the same process.
        base = ColorSegmenter(rng=args.seed, **color_options)
        b_boxes, b_scores, _ = run(base, paths, truths)
        b = detection_metrics(
            b_boxes, b_scores, truths, iou_threshold=0.5, score_threshold=base.config.min_score
        )
        m = results["all"]
        print(
            f"vs the colour segmenter on the same images: F1 {m.f1:.3f} / {b.f1:.3f} "
            f"({m.f1 / max(b.f1, 1e-9):.2f}x), AP {m.ap:.3f} / {b.ap:.3f} "
            f"({m.ap / max(b.ap, 1e-9):.2f}x), recall {m.recall:.3f} / {b.recall:.3f}"
        )
    out = args.out
    if out is None:
        out = Path(tempfile.mkdtemp(prefix="pomona-bench-")) / "pr_segment2d_real.png"
    out.parent.mkdir(parents=True, exist_ok=True)
    plot_pr_curve(
        {k: v for k, v in results.items() if v.n_true > 0},
        out,
        title=f"{args.segmenter} segmenter, AppleBBCH81 val (box IoU >= 0.5)",
    )
    print(f"PR curve: {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
