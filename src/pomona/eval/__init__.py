"""Evaluation: matching and metrics against truth."""

from pomona.eval.detection import (
    COCO_AREA_RANGES,
    DetectionMetrics,
    Matching,
    average_precision,
    box_area,
    box_iou,
    boxes_from_masks,
    detection_metrics,
    mask_coverage,
    mask_iou,
    match_detections,
    plot_pr_curve,
)

__all__ = [
    "COCO_AREA_RANGES",
    "DetectionMetrics",
    "Matching",
    "average_precision",
    "box_area",
    "box_iou",
    "boxes_from_masks",
    "detection_metrics",
    "mask_coverage",
    "mask_iou",
    "match_detections",
    "plot_pr_curve",
]
