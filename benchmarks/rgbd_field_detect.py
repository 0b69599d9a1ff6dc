"""The field benchmark's segmenter row: the RGB-D road as ``pomona rgbd --sizing field`` runs it
on a sensor's frames (its own colour segmenter, then the 3D stages), scored by matching its
detections to the true fruits (``bench_rgbd.py --realism field``; :mod:`rgbd_field`).

Each frame's detections are matched one to one to the true visible masks by mask IoU >= 0.5,
greedily by score (:func:`pomona.eval.detection.match_detections`, as ``pomona evaluate`` and the
ideal benchmark's rows). Truths under 10 % or 100 pixels visible are ignored (a detection
matched to one counts neither way). Of the detections:

- *matched*: sized fruits, scored by :func:`pomona.eval.baselines.size_metrics`;
- *leaf / background*: unmatched, and under half of its mask on any fruit;
- *merged*: a mask that covers at least half of each of two or more true fruits' visible
  pixels (``pomona.eval.fruits``' merge rule; fruits not ignored), matched or not.

Fused: the sequence's records as ``pomona rgbd`` writes them (tracked, fused, fruits found
again), matched per frame the same way; a fruit's fused diameter is its record's in the most
visible frame it was matched in.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pomona.eval.baselines import size_metrics
from pomona.eval.detection import mask_coverage, mask_iou, match_detections
from pomona.io.coco import decode_rle

MIN_VISIBLE, MIN_PIXELS = 0.10, 100
MERGE_COVER = 0.5
MIN_DEPTH_SHARE = 0.2  # a missed fruit with less valid depth is one the sensor did not range


@dataclass(frozen=True)
class Detections:
    """One frame's detections: ``masks`` (N, H, W) bool, ``scores``, ``diameters`` and
    ``stds`` (N,) metres."""

    masks: np.ndarray
    scores: np.ndarray
    diameters: np.ndarray
    stds: np.ndarray


@dataclass(frozen=True)
class SegFrame:
    """A frame the segmenter road ran on: its sequence and index, the road's result, the
    (H, W) true instance ids, the truth's fruits (``pomona.synth.truth``), depth and
    intrinsics (for the tracking's re-finding)."""

    seq: str
    frame: int
    result: object
    ids: np.ndarray
    fruits: tuple
    depth: np.ndarray
    intrinsics: object


def frame_detections(result) -> Detections:
    """A :class:`pomona.pipelines.rgbd.FrameResult`'s fruits as :class:`Detections`."""
    f = result.fruits
    shape = (0, 0) if not f else f[0].image_shape
    return Detections(
        np.array([x.mask for x in f], bool).reshape(-1, *shape),
        np.array([x.score for x in f], float),
        np.array([x.estimate.diameter for x in f], float),
        np.array([x.estimate.diameter_std for x in f], float),
    )


def record_detections(records, own: Detections) -> Detections:
    """A frame's tracked records (its own fruits first, then those found again) as
    :class:`Detections`: the own fruits' masks, the extras' from their RLE."""
    extra = [decode_rle(r.mask_rle) for r in records[len(own.scores) :]]
    shape = own.masks.shape[1:] if len(own.masks) else np.shape(extra[0]) if extra else (0, 0)
    masks = np.concatenate([own.masks, np.array(extra, bool).reshape(-1, *shape)])
    return Detections(
        masks,
        np.array([r.score for r in records], float),
        np.array([r.diameter for r in records], float),
        np.array([r.diameter_std for r in records], float),
    )


def score_frame(det: Detections, ids: np.ndarray, fruits, depth: np.ndarray) -> dict:
    """Counts and matched sizes of one frame (see the module docstring); ``depth`` (H, W)
    metres tells the missed fruits the sensor gave (almost) no depth on."""
    fruits = [t for t in fruits if t.visible_pixels > 0]
    true = np.array([ids == t.id for t in fruits], bool).reshape(-1, *ids.shape)
    ignore = np.array(
        [t.visible_fraction < MIN_VISIBLE or t.visible_pixels < MIN_PIXELS for t in fruits], bool
    )
    n = len(det.scores)
    m = match_detections(mask_iou(det.masks, true), det.scores, 0.5, true_ignore=ignore)
    on_fruit = (det.masks & (ids > 0)).reshape(n, -1).sum(1) / np.maximum(
        det.masks.reshape(n, -1).sum(1), 1
    )
    cover = mask_coverage(det.masks, true) if n and len(fruits) else np.zeros((n, len(fruits)))
    unmatched = m.pred_to_true < 0
    missed = np.flatnonzero((m.true_to_pred < 0) & ~ignore)
    no_depth = [k for k in missed if np.mean(depth[true[k]] > 0) < MIN_DEPTH_SHARE]
    matched = []
    for p in np.flatnonzero(m.tp):
        t = fruits[m.pred_to_true[p]]
        matched.append((det.diameters[p], det.stds[p], t.diameter_m, t.visible_fraction, t.id))
    return {
        "n_det": int(n - m.pred_ignored.sum()),
        "tp": int(m.tp.sum()),
        "n_true": int((~ignore).sum()),
        "leaf": int(np.sum(unmatched & (on_fruit < 0.5))),
        "missed": len(missed),
        "no_depth": len(no_depth),
        "merged": int(np.sum((cover[:, ~ignore] >= MERGE_COVER).sum(1) >= 2)),
        "matched": matched,
    }


KEYS = ("n_det", "tp", "n_true", "leaf", "merged", "missed", "no_depth")


def _track(frames: list[SegFrame], options=None) -> list[list]:
    """Each frame's records as ``pomona rgbd`` writes a sequence (tracked over its frames with
    ``options``, :class:`pomona.rgbd.track.TrackOptions`)."""
    from pomona.pipelines import rgbd as road
    from pomona.pipelines.tracking import track_records

    recs = [(f"f{k}", road.fruit_records(f.result)) for k, f in enumerate(frames)]
    tracked = track_records(recs, options)
    return [
        tracked.refind(k, f.depth, f.intrinsics, f.result.depth_noise) for k, f in enumerate(frames)
    ]


def _summary(scores: list[dict], fruit_level: list[tuple] | None = None) -> dict:
    """Detection rates and size metrics over frames' :func:`score_frame` dicts (sizes: each
    matched view, or ``fruit_level``'s (est, std, true) rows)."""
    tot = {k: sum(s[k] for s in scores) for k in KEYS}
    rows = fruit_level if fruit_level is not None else [m for s in scores for m in s["matched"]]
    est, std, true = (np.array([r[i] for r in rows], float) for i in range(3))
    sizes = size_metrics(est, true, std)
    fp = tot["n_det"] - tot["tp"]
    return {
        **tot,
        "fp": fp,
        "precision": tot["tp"] / max(tot["n_det"], 1),
        "recall": tot["tp"] / max(tot["n_true"], 1),
        "sizes": sizes,
        "oversize": int(np.sum(est - true > 0.010)),
    }


def score_segmenter(frames: list[SegFrame], track_options=None) -> dict[str, dict]:
    """``{"frame": ..., "fused": ...}`` summaries of the frames (grouped by sequence, in order):
    each frame alone, and the sequence's tracked records (tracked with ``track_options``)."""
    per, fused, best = [], [], {}
    by_seq: dict[str, list[SegFrame]] = {}
    for f in frames:
        by_seq.setdefault(f.seq, []).append(f)
    for seq, group in by_seq.items():
        tracked = _track(group, track_options)
        for f, recs in zip(group, tracked, strict=True):
            own = frame_detections(f.result)
            per.append(score_frame(own, f.ids, f.fruits, f.depth))
            s = score_frame(record_detections(recs, own), f.ids, f.fruits, f.depth)
            fused.append(s)
            for est, std, true, vf, tid in s["matched"]:
                key = (seq, tid)
                if key not in best or vf > best[key][3]:
                    best[key] = (est, std, true, vf)
    return {"frame": _summary(per), "fused": _summary(fused, list(best.values()))}


def fmt_segmenter(label: str, s: dict) -> str:
    """One markdown row: detections, P / R, leaf, merged, then the matched fruits' sizes."""
    m = s["sizes"]
    return (
        f"| {label} | {s['n_det']} | {s['precision']:.3f} | {s['recall']:.3f} | {s['leaf']} | "
        f"{s['merged']} | {s['missed']} ({s['no_depth']}) | {m.n} | {m.mae_mm:5.2f} | "
        f"{m.rmse_mm:5.2f} | {m.bias_mm:+5.2f} | {m.r2:5.2f} | {m.z_rms:5.2f} | "
        f"{m.within_2std:.0%} | {s['oversize']} |"
    )


SEG_HEAD = (
    "| level, method | detections | P | R | leaf / bg | merged | missed (no depth) | matched | "
    "MAE | RMSE | bias | R2 | z RMS | <=2sd | >10 mm over |\n" + "|---" * 15 + "|"
)
