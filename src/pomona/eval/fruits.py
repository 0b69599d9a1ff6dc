"""How well located and sized fruits agree with the truth: detection, size, position, splitting.

Estimates are matched to truths per frame, one to one, greedily by descending score (as COCO does),
by 2D mask IoU >= 0.5 (the pomegranate paper's criterion) or, without masks, by 3D centre distance
within a fraction of the true radius. Then:

* detection: precision, recall, F1 at the operating point, AP (all-point interpolation) and the
  precision-recall curve, via :mod:`pomona.eval.detection`;
* size: RMSE of the radius (half the maximum cross-section diameter) and R² of the diameter over
  matched fruits;
* position: mean absolute error of the 3D centre (Euclidean distance), camera frame;
* everything again by occlusion class (easy / common / hard): truths of the other classes are
  ignored there, COCO-style (an estimate matched to one counts neither way);
* splitting: of the truth pairs that touch or overlap in the image, the share whose two fruits are
  both found as two different estimates. A pair that is not split is *merged* when one estimate
  covers at least half of each fruit's visible pixels (the two were taken for one fruit), else
  *missed* (a fruit of it was not found, or found with too poor a mask). The *separation* rate,
  split / (split + merged), asks the clustering's question alone: of the pairs found, how many
  came out as two fruits. Merges are only told apart with mask matching.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pomona.errors import InputError
from pomona.eval.detection import average_precision, mask_coverage, mask_iou, match_detections

OCCLUSION_CLASSES = ("easy", "common", "hard")


@dataclass(frozen=True)
class FramePredictions:
    """Estimates of one frame. Lengths in metres; ``masks`` (N, H, W) bool or None."""

    scores: np.ndarray
    centers: np.ndarray
    diameters: np.ndarray
    masks: np.ndarray | None = None


@dataclass(frozen=True)
class FrameTruth:
    """Truth of one frame. ``ids`` (M,), ``occlusion`` (M,) class names, ``pairs`` of ids that
    touch or overlap in the image; ``ignore`` (M,) bool marks truths too little visible to ask
    for (an estimate matched to one counts neither way, and missing one is no error)."""

    ids: np.ndarray
    centers: np.ndarray
    diameters: np.ndarray
    occlusion: np.ndarray
    masks: np.ndarray | None = None
    pairs: tuple[tuple[int, int], ...] = ()
    ignore: np.ndarray | None = None


@dataclass(frozen=True)
class GroupMetrics:
    """Metrics over one group of truths (all, or one occlusion class)."""

    n_true: int
    tp: int
    fp: int
    fn: int
    precision: float
    recall: float
    f1: float
    ap: float
    radius_rmse_mm: float
    radius_bias_mm: float
    diameter_r2: float
    center_mae_mm: float

    def as_dict(self) -> dict:
        return {k: (float(v) if isinstance(v, float) else v) for k, v in self.__dict__.items()}


@dataclass(frozen=True)
class FruitMetrics:
    """The evaluation of a run: overall, by occlusion class, splitting, and the PR curve."""

    overall: GroupMetrics
    by_class: dict
    split_pairs: int
    split_correct: int
    pr_recall: np.ndarray
    pr_precision: np.ndarray
    match: str
    split_merged: int = 0

    @property
    def split_rate(self) -> float:
        return self.split_correct / self.split_pairs if self.split_pairs else float("nan")

    @property
    def split_missed(self) -> int:
        """Pairs neither split nor merged: a fruit of them not found (or with too poor a mask)."""
        return self.split_pairs - self.split_correct - self.split_merged

    @property
    def separation_rate(self) -> float:
        """split / (split + merged): of the pairs found, the share split in two."""
        found = self.split_correct + self.split_merged
        return self.split_correct / found if found else float("nan")

    def split_summary(self) -> str:
        """One sentence on the touching pairs: split, merged, missed."""
        if not self.split_pairs:
            return "no touching or overlapping fruit pairs in the truth"
        text = (
            f"touching/overlapping pairs split correctly: {self.split_correct}/"
            f"{self.split_pairs} ({self.split_rate:.1%})"
        )
        if self.match == "mask":
            text += (
                f"; {self.split_merged} merged into one, {self.split_missed} with a fruit missed"
                f" (separation {self.separation_rate:.1%} of the pairs found)"
            )
        return text

    def as_dict(self) -> dict:
        return {
            "match": self.match,
            "overall": self.overall.as_dict(),
            "by_occlusion": {k: v.as_dict() for k, v in self.by_class.items()},
            "split": {
                "pairs": self.split_pairs,
                "correct": self.split_correct,
                "rate": self.split_rate,
                "merged": self.split_merged,
                "missed": self.split_missed,
                "separation_rate": self.separation_rate,
            },
        }

    def table(self) -> list[list[str]]:
        """Rows for printing: a header, then overall and each class."""
        head = ["group", "truths", "P", "R", "F1", "AP", "radius RMSE mm", "R2", "centre MAE mm"]
        rows = [head]
        for name, g in [("all", self.overall), *self.by_class.items()]:
            rows.append(
                [
                    name,
                    str(g.n_true),
                    f"{g.precision:.3f}",
                    f"{g.recall:.3f}",
                    f"{g.f1:.3f}",
                    f"{g.ap:.3f}",
                    f"{g.radius_rmse_mm:.2f}",
                    f"{g.diameter_r2:.3f}",
                    f"{g.center_mae_mm:.2f}",
                ]
            )
        return rows


def _similarity(pred: FramePredictions, truth: FrameTruth, match: str) -> np.ndarray:
    n, m = len(pred.scores), len(truth.ids)
    if n == 0 or m == 0:
        return np.zeros((n, m))
    if match == "mask":
        if pred.masks is None or truth.masks is None:
            raise InputError("evaluate: mask matching needs masks of estimates and truths")
        return mask_iou(pred.masks, truth.masks)
    # Centre matching: 1 at the same centre, 0.5 at half the true radius, 0 beyond the radius.
    d = np.linalg.norm(pred.centers[:, None, :] - truth.centers[None, :, :], axis=2)
    r = 0.5 * truth.diameters[None, :]
    return np.clip(1.0 - d / r, 0.0, 1.0)


def _group(
    records: list[tuple[np.ndarray, np.ndarray, np.ndarray, int]],
    sizes: list[tuple[float, float]],
    centers: list[float],
    score_threshold: float,
) -> GroupMetrics:
    """records: per frame (scores, tp flags, ignored flags, n_true)."""
    scores = np.concatenate([r[0] for r in records]) if records else np.zeros(0)
    tp = np.concatenate([r[1] for r in records]) if records else np.zeros(0, bool)
    ign = np.concatenate([r[2] for r in records]) if records else np.zeros(0, bool)
    n_true = int(sum(r[3] for r in records))
    keep = ~ign
    scores, tp = scores[keep], tp[keep]
    order = np.argsort(-scores, kind="stable")
    ctp = np.cumsum(tp[order])
    cfp = np.cumsum(~tp[order])
    recall = ctp / max(n_true, 1)
    precision = ctp / np.maximum(ctp + cfp, 1)
    ap = average_precision(recall, precision) if n_true and len(scores) else 0.0
    op = scores >= score_threshold
    n_tp, n_fp = int(tp[op].sum()), int((~tp[op]).sum())
    fn = n_true - n_tp
    p = n_tp / (n_tp + n_fp) if n_tp + n_fp else 0.0
    r = n_tp / n_true if n_true else 0.0
    f1 = 2 * p * r / (p + r) if p + r else 0.0
    if sizes:
        est, tru = np.array(sizes).T
        err = 0.5 * (est - tru)
        rmse = float(np.sqrt(np.mean(err**2)) * 1000)
        bias = float(np.mean(err) * 1000)
        ss_tot = float(np.sum((tru - tru.mean()) ** 2))
        r2 = 1.0 - float(np.sum((est - tru) ** 2)) / ss_tot if ss_tot > 0 else float("nan")
        mae = float(np.mean(centers) * 1000)
    else:
        rmse = bias = r2 = mae = float("nan")
    return GroupMetrics(n_true, n_tp, n_fp, fn, p, r, f1, float(ap), rmse, bias, r2, mae)


def evaluate_fruits(
    predictions: list[FramePredictions],
    truths: list[FrameTruth],
    *,
    match: str = "mask",
    iou_threshold: float = 0.5,
    score_threshold: float = 0.0,
) -> FruitMetrics:
    """Match estimates to truth frame by frame and compute every metric of the module docstring.

    Args:
        predictions, truths: one entry per frame, in the same order.
        match: "mask" (IoU of 2D masks) or "center" (3D centre within the true radius; the
            similarity is ``1 - distance / radius``, so ``iou_threshold`` 0.5 means within half
            the radius).
        iou_threshold: least similarity for a match.
        score_threshold: operating point for precision/recall/F1.
    """
    if len(predictions) != len(truths):
        raise InputError(
            f"evaluate: {len(predictions)} frames of estimates but {len(truths)} of truth"
        )
    if match not in ("mask", "center"):
        raise InputError(f"evaluate: match must be 'mask' or 'center', got {match!r}")
    groups = ("all", *OCCLUSION_CLASSES)
    recs = {g: [] for g in groups}
    sizes = {g: [] for g in groups}
    cerr = {g: [] for g in groups}
    split_pairs = split_ok = split_merged = 0
    for pred, truth in zip(predictions, truths, strict=True):
        sim = _similarity(pred, truth, match)
        occ = np.asarray(truth.occlusion)
        base = np.zeros(len(truth.ids), bool) if truth.ignore is None else truth.ignore
        for g in groups:
            ignore = base.copy() if g == "all" else base | (occ != g)
            m = match_detections(sim, pred.scores, iou_threshold, true_ignore=ignore)
            recs[g].append((pred.scores, m.tp, m.pred_ignored, int((~ignore).sum())))
            for p_i in np.flatnonzero(m.tp & (pred.scores >= score_threshold)):
                t_i = m.pred_to_true[p_i]
                sizes[g].append((pred.diameters[p_i], truth.diameters[t_i]))
                cerr[g].append(float(np.linalg.norm(pred.centers[p_i] - truth.centers[t_i])))
            if g == "all":
                index = {int(i): k for k, i in enumerate(truth.ids)}
                cover = None
                for a, b in truth.pairs:
                    if a not in index or b not in index or base[index[a]] or base[index[b]]:
                        continue
                    split_pairs += 1
                    ia, ib = index[a], index[b]
                    pa, pb = m.true_to_pred[ia], m.true_to_pred[ib]
                    if pa >= 0 and pb >= 0 and pa != pb:
                        split_ok += 1
                    elif match == "mask" and len(pred.scores):
                        if cover is None:
                            cover = mask_coverage(pred.masks, truth.masks)
                        split_merged += int(np.any((cover[:, ia] >= 0.5) & (cover[:, ib] >= 0.5)))
    overall = _group(recs["all"], sizes["all"], cerr["all"], score_threshold)
    by_class = {g: _group(recs[g], sizes[g], cerr[g], score_threshold) for g in OCCLUSION_CLASSES}
    scores = np.concatenate([r[0] for r in recs["all"]]) if recs["all"] else np.zeros(0)
    tp = np.concatenate([r[1] for r in recs["all"]]) if recs["all"] else np.zeros(0, bool)
    order = np.argsort(-scores, kind="stable")
    ctp = np.cumsum(tp[order])
    recall = ctp / max(overall.n_true, 1)
    precision = ctp / np.arange(1, len(order) + 1)
    return FruitMetrics(
        overall, by_class, split_pairs, split_ok, recall, precision, match, split_merged
    )


def plot_pr(metrics: FruitMetrics, path) -> None:
    """Write the precision-recall curve as a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(4.5, 4), dpi=100)
    ax.plot(metrics.pr_recall, metrics.pr_precision, color="#b5302a")
    ax.set_xlim(0, 1.02)
    ax.set_ylim(0, 1.02)
    ax.set_xlabel("recall")
    ax.set_ylabel("precision")
    ax.set_title(f"AP {metrics.overall.ap:.3f}, F1 {metrics.overall.f1:.3f}")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
