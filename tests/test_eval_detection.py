"""Detection metrics: IoU, greedy matching and AP on hand-computed cases."""

from __future__ import annotations

import numpy as np
import pytest

from pomona.errors import InputError
from pomona.eval.detection import (
    average_precision,
    box_iou,
    boxes_from_masks,
    detection_metrics,
    mask_coverage,
    mask_iou,
    match_detections,
    plot_pr_curve,
)
from pomona.eval.fruits import FramePredictions, FrameTruth, evaluate_fruits


def test_box_iou_hand_computed():
    a = np.array([[0, 0, 10, 10], [0, 0, 2, 2]], float)
    b = np.array([[5, 0, 15, 10], [20, 20, 30, 30], [0, 0, 10, 10]], float)
    iou = box_iou(a, b)
    assert iou.shape == (2, 3)
    np.testing.assert_allclose(iou[0], [50 / 150, 0.0, 1.0])
    np.testing.assert_allclose(iou[1], [0.0, 0.0, 4 / 100])
    assert box_iou(np.zeros((0, 4)), b).shape == (0, 3)


@pytest.mark.parametrize("bad", [np.zeros((3, 5)), np.zeros(4), np.array([[5, 0, 1, 1.0]])])
def test_box_iou_bad_shapes(bad):
    with pytest.raises(InputError):
        box_iou(bad, np.zeros((1, 4)))


def test_mask_iou_matches_dense_and_boxes():
    rng = np.random.default_rng(0)
    a = rng.random((4, 20, 30)) > 0.6
    b = rng.random((3, 20, 30)) > 0.5
    dense = (a[:, None] & b[None]).sum((2, 3)) / (a[:, None] | b[None]).sum((2, 3))
    np.testing.assert_allclose(mask_iou(a, b), dense)
    np.testing.assert_allclose(mask_iou(list(a), list(b)), dense)
    m = np.zeros((2, 12, 12), bool)
    m[0, 2:5, 3:9] = True
    m[1, 0:12, 0:1] = True
    np.testing.assert_array_equal(boxes_from_masks(m), [[3, 2, 9, 5], [0, 0, 1, 12]])
    with pytest.raises(InputError, match="image size"):
        mask_iou(a, np.zeros((1, 20, 31), bool))
    with pytest.raises(InputError, match="boolean"):
        mask_iou(a.astype(float), b)


def test_match_greedy_by_score_one_to_one():
    # Two detections overlap truth 0; the higher-scoring one takes it even with a lower IoU.
    iou = np.array([[0.6, 0.0], [0.9, 0.55], [0.0, 0.3]])
    scores = np.array([0.9, 0.8, 0.7])
    m = match_detections(iou, scores, 0.5)
    np.testing.assert_array_equal(m.pred_to_true, [0, 1, -1])
    np.testing.assert_array_equal(m.true_to_pred, [0, 1])
    np.testing.assert_allclose(m.iou, [0.6, 0.55, 0.0])
    np.testing.assert_array_equal(m.tp, [True, True, False])
    # The best-IoU free truth is taken.
    m2 = match_detections(np.array([[0.6, 0.8]]), np.array([1.0]))
    assert m2.pred_to_true[0] == 1
    with pytest.raises(InputError, match="scores"):
        match_detections(iou, scores[:2])
    with pytest.raises(InputError, match="iou_threshold"):
        match_detections(iou, scores, 0.0)


def test_average_precision_hand_computed():
    # Ranking T, F, T with 3 truths: recall 1/3, 1/3, 2/3; precision 1, 1/2, 2/3.
    r = np.array([1, 1, 2]) / 3
    p = np.array([1, 0.5, 2 / 3])
    # All-point: 1/3 * 1 + 0 + 1/3 * 2/3 = 5/9.
    assert average_precision(r, p, "all") == pytest.approx(5 / 9)
    # COCO 101: recall points 0..0.33 (34 points) at 1, 0.34..0.66 (33 points) at 2/3, rest 0.
    assert average_precision(r, p, "coco101") == pytest.approx((34 * 1 + 33 * 2 / 3) / 101)
    with pytest.raises(InputError):
        average_precision(r, p, "voc07")


def test_detection_metrics_over_images():
    t1 = np.array([[0, 0, 10, 10], [20, 20, 30, 30]], float)
    t2 = np.array([[0, 0, 10, 10]], float)
    p1 = np.array([[0, 0, 10, 10], [50, 50, 60, 60]], float)  # TP (0.9), FP (0.8)
    p2 = np.array([[1, 0, 10, 10], [0, 0, 10, 10]], float)  # TP (0.7), duplicate FP (0.2)
    s1, s2 = np.array([0.9, 0.8]), np.array([0.7, 0.2])
    m = detection_metrics([p1, p2], [s1, s2], [t1, t2], score_threshold=0.5)
    assert (m.tp, m.fp, m.fn, m.n_true) == (2, 1, 1, 3)
    assert m.precision == pytest.approx(2 / 3) and m.recall == pytest.approx(2 / 3)
    assert m.f1 == pytest.approx(2 / 3)
    assert m.ap == pytest.approx(5 / 9)  # ranking T, F, T, F over 3 truths
    np.testing.assert_allclose(m.pr_scores, [0.9, 0.8, 0.7, 0.2])
    np.testing.assert_allclose(m.pr_recall, [1 / 3, 1 / 3, 2 / 3, 2 / 3])
    assert m.best_f1 == pytest.approx(2 / 3) and m.best_f1_threshold == pytest.approx(0.7)
    # Perfect detections give AP 1; none give AP 0 and recall 0.
    perfect = detection_metrics([t1, t2], [np.ones(2), np.ones(1)], [t1, t2])
    assert perfect.ap == pytest.approx(1.0) and perfect.f1 == pytest.approx(1.0)
    empty = detection_metrics([np.zeros((0, 4))] * 2, [np.zeros(0)] * 2, [t1, t2])
    assert empty.ap == 0.0 and empty.recall == 0.0 and empty.fn == 3


def test_detection_metrics_area_range_and_masks():
    t = np.array([[0, 0, 10, 10], [0, 0, 100, 100]], float)  # small (100 px²), large
    p = np.array([[0, 0, 10, 10], [200, 200, 202, 202], [0, 0, 100, 100]], float)
    s = np.array([0.9, 0.8, 0.7])
    small = detection_metrics([p], [s], [t], area_range="small")
    assert (small.tp, small.fp, small.n_true) == (1, 1, 1)
    large = detection_metrics([p], [s], [t], area_range="large")
    # The small TP matches an ignored truth (neither TP nor FP); the small FP is outside the range.
    assert (large.tp, large.fp, large.n_true) == (1, 0, 1)
    masks_t = np.zeros((2, 120, 120), bool)
    masks_t[0, :10, :10] = True
    masks_t[1, :100, :100] = True
    masks_p = masks_t[[0, 1]].copy()
    masks_p[1, :, 45:] = False  # mask IoU 0.45 with the large truth, though its box IoU is 1
    pm = detection_metrics(
        [p[[0, 2]]], [s[[0, 2]]], [t], pred_masks=[masks_p], true_masks=[masks_t]
    )
    assert (pm.tp, pm.fp) == (1, 1)
    with pytest.raises(InputError, match="both"):
        detection_metrics([p], [s], [t], pred_masks=[masks_p])
    with pytest.raises(InputError, match="scores"):
        detection_metrics([p], [s[:2]], [t])
    with pytest.raises(InputError, match="one entry per image"):
        detection_metrics([p], [s], [t, t])
    with pytest.raises(InputError, match="area range"):
        detection_metrics([p], [s], [t], area_range="huge")


def test_plot_pr_curve(tmp_path):
    t = [np.array([[0, 0, 10, 10]], float)]
    m = detection_metrics(t, [np.ones(1)], t)
    out = plot_pr_curve({"a": m, "b": m}, tmp_path / "pr.png")
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with pytest.raises(InputError, match="does not exist"):
        plot_pr_curve(m, tmp_path / "missing" / "pr.png")


def test_mask_coverage_hand_computed():
    a = np.zeros((2, 4, 4), bool)
    a[0, :2] = True  # top half
    a[1] = True
    b = np.zeros((2, 4, 4), bool)
    b[0, :, :2] = True  # left half: a[0] covers 4 of its 8 pixels
    np.testing.assert_allclose(mask_coverage(a, b), [[0.5, 0.0], [1.0, 0.0]])
    assert mask_coverage(a[:0], b).shape == (0, 2)


def _discs(centres, r=10, size=64):
    yy, xx = np.mgrid[:size, :size]
    return np.stack([(xx - cx) ** 2 + (yy - cy) ** 2 <= r * r for cx, cy in centres])


@pytest.mark.parametrize(
    "case, expect",
    [("split", (1, 0, 1.0)), ("merged", (0, 1, 0.0)), ("missed", (0, 0, float("nan")))],
)
def test_touching_pairs_split_merged_or_missed(case, expect):
    """Two touching discs: found as two, merged into one mask, or one of them not found."""
    masks = _discs([(20, 32), (40, 32)])
    truth = FrameTruth(
        ids=np.array([1, 2]),
        centers=np.zeros((2, 3)),
        diameters=np.full(2, 0.08),
        occlusion=np.array(["easy", "easy"]),
        masks=masks,
        pairs=((1, 2),),
    )
    pred_masks = {"split": masks, "merged": masks.any(0)[None], "missed": masks[:1]}[case]
    n = len(pred_masks)
    pred = FramePredictions(np.ones(n), np.zeros((n, 3)), np.full(n, 0.08), pred_masks)
    m = evaluate_fruits([pred], [truth])
    correct, merged, separation = expect
    assert (m.split_pairs, m.split_correct, m.split_merged) == (1, correct, merged)
    np.testing.assert_equal(m.separation_rate, separation)
    d = m.as_dict()["split"]
    assert d["missed"] == 1 - correct - merged
    assert ("1 merged into one" in m.split_summary()) == (case == "merged")
