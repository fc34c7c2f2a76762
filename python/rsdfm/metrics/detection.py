"""nuScenes-style 3D detection metrics, adapted to our classes (paper §Evaluation Metrics).

- Matching: by 2D centre distance on the ground plane, greedily in descending score over all frames of a
  class, each prediction taking the nearest still-unmatched GT of its frame if closer than the threshold.
- AP: precision interpolated at 101 recall points (0, 0.01, …, 1; 0 beyond the highest recall reached),
  then the area over recall > 0.1 of the precision above 0.1, normalised to [0, 1]:
  ``AP = mean_{r > 0.1}(max(p(r) − 0.1, 0)) / 0.9``. mAP is the mean over classes × thresholds
  {0.5, 1, 2, 4} m.
- TP errors at the 2 m threshold, averaged over the class's true positives, then over classes: ATE
  (centre distance, m), ASE (1 − IoU of the boxes after aligning centre and yaw), AOE (smallest yaw
  difference, rad). A class with GT but no true positive scores 1 on each error (as nuScenes).
- Classes without GT in the evaluated scope are excluded from every mean and listed in
  ``excluded_classes``.

Boxes are ``[·, 9]`` (x, y, z, w, l, h, yaw, vx, vy) in the frame of their ego; a scope is a centred square
of the ego's ground frame (long range: the full 150 × 150 m grid; short range: the central 75 × 75 m).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

THRESHOLDS = (0.5, 1.0, 2.0, 4.0)
TP_THRESHOLD = 2.0
MIN_RECALL = 0.1
MIN_PRECISION = 0.1
RECALL_POINTS = 101


@dataclass(frozen=True)
class EgoFrame:
    """Predictions and GT of one ego in one frame, in that ego's ground frame."""

    pred_boxes: np.ndarray  # [K, 9]
    pred_scores: np.ndarray  # [K]
    pred_labels: np.ndarray  # [K]
    gt_boxes: np.ndarray  # [M, 9]
    gt_labels: np.ndarray  # [M]

    def in_scope(self, half_extent: float) -> EgoFrame:
        """The predictions and GT whose centres lie inside [-half_extent, half_extent)²."""

        def inside(boxes: np.ndarray) -> np.ndarray:
            return (np.abs(boxes[:, 0]) < half_extent) & (np.abs(boxes[:, 1]) < half_extent)

        pred, gt = inside(self.pred_boxes), inside(self.gt_boxes)
        return EgoFrame(
            self.pred_boxes[pred],
            self.pred_scores[pred],
            self.pred_labels[pred],
            self.gt_boxes[gt],
            self.gt_labels[gt],
        )


def average_precision(precision: np.ndarray, recall: np.ndarray) -> float:
    """nuScenes AP from the cumulative precision/recall of score-sorted predictions."""
    if len(precision) == 0:
        return 0.0
    recall_points = np.linspace(0.0, 1.0, RECALL_POINTS)
    interpolated = np.interp(recall_points, recall, precision, right=0.0)
    first = round(100 * MIN_RECALL) + 1  # recall points strictly above MIN_RECALL
    above = np.clip(interpolated[first:] - MIN_PRECISION, 0.0, None)
    return float(above.mean() / (1.0 - MIN_PRECISION))


def aligned_iou(size_a: np.ndarray, size_b: np.ndarray) -> float:
    """3D IoU of two boxes of sizes (w, l, h) sharing centre and yaw."""
    intersection = float(np.prod(np.minimum(size_a, size_b)))
    return intersection / (float(np.prod(size_a)) + float(np.prod(size_b)) - intersection)


def yaw_difference(a: float, b: float) -> float:
    """Smallest absolute difference of two yaws, in [0, π]."""
    diff = (a - b + np.pi) % (2 * np.pi) - np.pi
    return float(abs(diff))


@dataclass(frozen=True)
class _Matching:
    precision: np.ndarray
    recall: np.ndarray
    errors: np.ndarray  # [TP, 3] translation, scale, orientation


def match_class(frames: Sequence[EgoFrame], label: int, threshold: float) -> _Matching:
    """Greedy matching of one class at one distance threshold over all frames."""
    gts = [f.gt_boxes[f.gt_labels == label] for f in frames]
    num_gt = sum(len(g) for g in gts)
    preds = [
        (float(score), frame, box)
        for frame, f in enumerate(frames)
        for score, box in zip(
            f.pred_scores[f.pred_labels == label], f.pred_boxes[f.pred_labels == label], strict=True
        )
    ]
    preds.sort(key=lambda p: -p[0])  # stable: ties keep frame order
    taken = [np.zeros(len(g), dtype=bool) for g in gts]
    is_tp = np.zeros(len(preds), dtype=bool)
    errors = []
    for k, (_, frame, box) in enumerate(preds):
        gt = gts[frame]
        if len(gt) == 0:
            continue
        dist = np.hypot(gt[:, 0] - box[0], gt[:, 1] - box[1])
        dist[taken[frame]] = np.inf
        best = int(np.argmin(dist))
        if dist[best] < threshold:
            taken[frame][best] = True
            is_tp[k] = True
            match = gt[best]
            errors.append(
                (float(dist[best]), 1.0 - aligned_iou(box[3:6], match[3:6]), yaw_difference(box[6], match[6]))
            )
    tp = np.cumsum(is_tp)
    fp = np.cumsum(~is_tp)
    precision = tp / np.maximum(tp + fp, 1)
    recall = tp / max(num_gt, 1)
    return _Matching(precision, recall, np.array(errors, dtype=float).reshape(-1, 3))


def evaluate_detections(
    frames: Sequence[EgoFrame],
    classes: Sequence[str],
    half_extent: float | None = None,
    thresholds: Sequence[float] = THRESHOLDS,
) -> dict:
    """mAP, mATE, mASE, mAOE (and per class) over ego frames, optionally restricted to a centred scope.

    Returns a JSON-ready dict; the means are ``None`` when no class has GT in the scope.
    """
    if half_extent is not None:
        frames = [f.in_scope(half_extent) for f in frames]
    per_class: dict[str, dict] = {}
    excluded = []
    for label, name in enumerate(classes):
        num_gt = int(sum((f.gt_labels == label).sum() for f in frames))
        if num_gt == 0:
            excluded.append(name)
            continue
        entry: dict = {"num_gt": num_gt}
        aps = []
        for threshold in thresholds:
            matching = match_class(frames, label, threshold)
            ap = average_precision(matching.precision, matching.recall)
            entry[f"AP@{threshold:g}"] = ap
            aps.append(ap)
            if threshold == TP_THRESHOLD:
                errors = matching.errors.mean(axis=0) if len(matching.errors) else np.ones(3)
                entry["ATE"], entry["ASE"], entry["AOE"] = (float(e) for e in errors)
        entry["AP"] = float(np.mean(aps))
        per_class[name] = entry
    summary: dict = {"mAP": None, "mATE": None, "mASE": None, "mAOE": None}
    if per_class:
        summary["mAP"] = float(np.mean([e["AP"] for e in per_class.values()]))
        if TP_THRESHOLD in thresholds:
            for key in ("ATE", "ASE", "AOE"):
                summary[f"m{key}"] = float(np.mean([e[key] for e in per_class.values()]))
    return {**summary, "classes": per_class, "excluded_classes": excluded}
