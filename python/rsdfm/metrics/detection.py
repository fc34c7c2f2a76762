"""nuScenes-style 3D detection metrics, adapted to our classes (paper §Evaluation Metrics).

Each step follows the nuScenes devkit (``nuscenes/eval/detection/algo.py``: ``accumulate``, ``calc_ap``,
``calc_tp``) so that the same boxes give the same numbers:

- Order: the predictions of a class over all frames, by descending score; ties from the last prediction
  to the first (frames in order, boxes in order within a frame), as the devkit's
  ``sorted((score, index))[::-1]``.
- Matching: greedily in that order, each prediction taking the nearest still-unmatched GT of its frame if
  its 2D centre distance on the ground plane is below the threshold.
- AP: precision interpolated at 101 recall points (0, 0.01, …, 1; 0 beyond the highest recall reached),
  then the area over recall > 0.1 of the precision above 0.1, normalised to [0, 1]:
  ``AP = mean_{r > 0.1}(max(p(r) − 0.1, 0)) / 0.9``. mAP is the mean over classes × thresholds
  {0.5, 1, 2, 4} m.
- TP errors at the 2 m threshold: ATE (centre distance, m), ASE (1 − IoU of the boxes after aligning
  centre and yaw), AOE (smallest yaw difference, rad). Per class, the running mean of each error over the
  true positives in score order is read at the score reached at each of the 101 recall points (linear in
  the score), and averaged over the recall points above 0.1 up to the highest recall reached. A class
  whose highest recall is ≤ 0.1 (or that has no true positive) scores 1 on each error. mATE, mASE, mAOE
  are the means over classes.
- Classes without GT in the evaluated scope are excluded from every mean and listed in
  ``excluded_classes`` (the devkit, evaluating a fixed class list, would score them AP 0 and errors 1).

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
RECALL_GRID = np.linspace(0.0, 1.0, RECALL_POINTS)
FIRST_POINT = round((RECALL_POINTS - 1) * MIN_RECALL) + 1  # the first recall point strictly above MIN_RECALL
SCORE_BINS = 1000
LOGIT_RANGE = (-3.0, 7.0)  # scores 0.047 to 0.999: the decoder keeps none below 0.05 by default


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
    interpolated = np.interp(RECALL_GRID, recall, precision, right=0.0)
    above = np.clip(interpolated[FIRST_POINT:] - MIN_PRECISION, 0.0, None)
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
    """One class at one threshold, its predictions in score order."""

    precision: np.ndarray  # [K] cumulative
    recall: np.ndarray  # [K] cumulative
    scores: np.ndarray  # [K]
    is_tp: np.ndarray  # [K] bool
    errors: np.ndarray  # [TP, 3] translation, scale, orientation, of the true positives in order


def score_order(scores: np.ndarray) -> np.ndarray:
    """Indices of ``scores`` ``[K]`` from the highest score down, ties from the last index to the first.

    The devkit's ``sorted((score, index))[::-1]``: a stable ascending sort, reversed.
    """
    return np.argsort(scores, kind="stable")[::-1]


@dataclass(frozen=True)
class ClassMatches:
    """One class's predictions over some frames, in score order (:func:`score_order` over the frames in
    order, boxes in order within a frame), each matched to the GT of its own frame.

    The greedy matching never crosses frames, so whether a prediction is a true positive depends only on
    its frame: the matches of a set of frames are the concatenation of theirs, re-sorted
    (:meth:`concatenate`), which is what lets :mod:`rsdfm.benchmark.statistics` recompute the pooled AP
    over a resampled set of scenes (from each scene's :func:`binned_record`).
    """

    scores: np.ndarray  # [K] descending
    is_tp: np.ndarray  # [T, K] bool: a true positive at each distance threshold
    errors: np.ndarray  # [K, 3] ATE, ASE, AOE at the error threshold (NaN where no TP there)
    num_gt: int

    @classmethod
    def concatenate(cls, parts: Sequence[ClassMatches], n_thresholds: int) -> ClassMatches:
        """The matches of the frames of ``parts`` together, in score order (ties: the later part first)."""
        if not parts:
            return cls(np.zeros(0), np.zeros((n_thresholds, 0), bool), np.zeros((0, 3)), 0)
        scores = np.concatenate([part.scores for part in parts])
        # Ties as score_order over the frames' original order: the later part first, each part's own
        # order kept (its ties already run from its last prediction to its first).
        part = np.repeat(np.arange(len(parts)), [len(p.scores) for p in parts])
        position = np.concatenate([np.arange(len(p.scores)) for p in parts])
        order = np.lexsort((position, -part, -scores))
        return cls(
            scores[order],
            np.concatenate([part.is_tp for part in parts], axis=1)[:, order],
            np.concatenate([part.errors for part in parts])[order],
            sum(part.num_gt for part in parts),
        )

    def at(self, threshold: int) -> _Matching:
        """Cumulative precision and recall at the ``threshold``-th distance threshold."""
        is_tp = self.is_tp[threshold]
        tp = np.cumsum(is_tp)
        fp = np.cumsum(~is_tp)
        precision = tp / np.maximum(tp + fp, 1)
        recall = tp / max(self.num_gt, 1)
        return _Matching(precision, recall, self.scores, is_tp, self.errors[is_tp])


def match_frame(
    frame: EgoFrame, label: int, thresholds: Sequence[float], error_threshold: float = TP_THRESHOLD
) -> ClassMatches:
    """Greedy matching of one class in one frame at each distance threshold: in score order, each
    prediction takes the nearest still-unmatched GT if its centre distance is below the threshold; the TP
    errors are those at ``error_threshold`` (NaN rows if it is not one of ``thresholds``)."""
    gt = frame.gt_boxes[frame.gt_labels == label]
    mine = frame.pred_labels == label
    order = score_order(frame.pred_scores[mine])
    boxes, scores = frame.pred_boxes[mine][order], frame.pred_scores[mine][order].astype(float)
    is_tp = np.zeros((len(thresholds), len(boxes)), dtype=bool)
    errors = np.full((len(boxes), 3), np.nan)
    for t, threshold in enumerate(thresholds):
        taken = np.zeros(len(gt), dtype=bool)
        for k, box in enumerate(boxes):
            if len(gt) == 0:
                break
            dist = np.hypot(gt[:, 0] - box[0], gt[:, 1] - box[1])
            dist[taken] = np.inf
            best = int(np.argmin(dist))  # the first of equally near GT, as the devkit
            if dist[best] < threshold:
                taken[best] = True
                is_tp[t, k] = True
                if threshold == error_threshold:
                    match = gt[best]
                    errors[k] = (
                        float(dist[best]),
                        1.0 - aligned_iou(box[3:6], match[3:6]),
                        yaw_difference(box[6], match[6]),
                    )
    return ClassMatches(scores, is_tp, errors, len(gt))


def match_class(frames: Sequence[EgoFrame], label: int, threshold: float) -> _Matching:
    """Greedy matching of one class at one distance threshold over all frames."""
    parts = [match_frame(f, label, (threshold,), threshold) for f in frames]
    return ClassMatches.concatenate(parts, 1).at(0)


def tp_errors(matching: _Matching) -> np.ndarray:
    """ATE, ASE, AOE ``[3]`` of one class, as the devkit's ``accumulate`` and ``calc_tp`` compute them.

    The running mean of each error over the true positives is read at the score the predictions reach at
    each recall point (``np.interp`` over the scores of the true positives), then averaged over the recall
    points from the first above ``MIN_RECALL`` to the highest recall reached (the last point whose
    interpolated score is non-zero); 1 for each error when that range is empty.
    """
    if len(matching.errors) == 0:
        return np.ones(3)
    confidence = np.interp(RECALL_GRID, matching.recall, matching.scores, right=0.0)  # [101]
    reached = np.nonzero(confidence)[0]
    last = int(reached[-1]) if len(reached) else 0
    if last < FIRST_POINT:
        return np.ones(3)
    running_mean = np.cumsum(matching.errors, axis=0) / np.arange(1, len(matching.errors) + 1)[:, None]
    tp_scores = matching.scores[matching.is_tp]
    # np.interp needs increasing abscissae: read the descending score curves backwards.
    at_recall = np.stack(
        [np.interp(confidence[::-1], tp_scores[::-1], running_mean[::-1, e])[::-1] for e in range(3)], axis=1
    )
    return at_recall[FIRST_POINT : last + 1].mean(axis=0)


def evaluate_detections(
    frames: Sequence[EgoFrame],
    classes: Sequence[str],
    half_extent: float | None = None,
    thresholds: Sequence[float] = THRESHOLDS,
) -> dict:
    """mAP, mATE, mASE, mAOE (and per class) over ego frames, optionally restricted to a centred scope.

    Returns a JSON-ready dict; the means are ``None`` when no class has GT in the scope.
    """
    return detection_scores(
        pooled_matches(frame_matches(frames, classes, half_extent, thresholds)), thresholds
    )


def frame_matches(
    frames: Sequence[EgoFrame],
    classes: Sequence[str],
    half_extent: float | None = None,
    thresholds: Sequence[float] = THRESHOLDS,
) -> list[dict[str, ClassMatches]]:
    """Each frame's matches per class (:func:`match_frame`), optionally in a centred scope."""
    if half_extent is not None:
        frames = [f.in_scope(half_extent) for f in frames]
    return [{name: match_frame(f, label, thresholds) for label, name in enumerate(classes)} for f in frames]


def pooled_matches(
    matches: Sequence[dict[str, ClassMatches]], n_thresholds: int = len(THRESHOLDS)
) -> dict[str, ClassMatches]:
    """Per class, the matches of frames (or scenes) ``matches`` together (:meth:`ClassMatches.concatenate`);
    empty for none."""
    names = list(matches[0]) if matches else []
    return {name: ClassMatches.concatenate([m[name] for m in matches], n_thresholds) for name in names}


def score_bins(scores: np.ndarray) -> np.ndarray:
    """The bin ``[K]`` of each score: :data:`SCORE_BINS` bins uniform in logit over :data:`LOGIT_RANGE`,
    the end bins open (a step of ~0.001 in score around 0.1, ~0.0025 around 0.5)."""
    low, high = LOGIT_RANGE
    clipped = np.clip(np.asarray(scores, float), 1e-12, 1 - 1e-12)
    logit = np.log(clipped) - np.log1p(-clipped)
    return np.clip(np.floor((logit - low) / (high - low) * SCORE_BINS), 0, SCORE_BINS - 1).astype(np.int64)


def binned_record(matches: ClassMatches) -> dict:
    """One class's matches as the compact JSON record of a scene: ``num_gt``, and per occupied score bin
    (:func:`score_bins`, from the highest down) the predictions ``count`` and the true positives ``tp``
    at each of the thresholds (``[T][bins]``). A scene's AP needs no more, up to ties within a bin."""
    bins, inverse = np.unique(score_bins(matches.scores), return_inverse=True)
    count = np.bincount(inverse, minlength=len(bins))
    tp = [np.bincount(inverse, weights=row, minlength=len(bins)) for row in matches.is_tp]
    return {
        "num_gt": matches.num_gt,
        "bins": bins[::-1].tolist(),
        "count": count[::-1].tolist(),
        "tp": [row[::-1].astype(int).tolist() for row in tp],
    }


def binned_average_precisions(count: np.ndarray, tp: np.ndarray, num_gt: np.ndarray) -> np.ndarray:
    """AP ``[R]`` of ``R`` pooled curves at once, as :func:`average_precision` computes it, from the
    predictions ``count`` and true positives ``tp`` ``[R, bins]`` per score bin (from the highest score
    down; each bin's predictions a block of tied ones) of ``num_gt`` ``[R]`` GT; NaN where there is none.

    The curves are interpolated in one ``np.interp``: curve ``r`` shifted to recall ``2r + [0, 1]``.
    """
    n_curves = len(count)
    if count.shape[1] == 0:  # no prediction in any curve
        return np.where(num_gt > 0, 0.0, np.nan)
    cumulative, cumulative_tp = np.cumsum(count, axis=1), np.cumsum(tp, axis=1)
    recall = cumulative_tp / np.where(num_gt > 0, num_gt, 1)[:, None]
    precision = np.divide(cumulative_tp, cumulative, out=np.zeros_like(recall), where=cumulative > 0)
    # Up to a curve's first prediction its first precision: np.interp's value left of the curve.
    first = precision[np.arange(n_curves), np.argmax(cumulative > 0, axis=1)][:, None]
    precision = np.concatenate([first, np.where(cumulative > 0, precision, first)], axis=1)
    recall = np.concatenate([np.zeros((n_curves, 1)), recall], axis=1)
    offset = 2.0 * np.arange(n_curves)[:, None]
    grid = RECALL_GRID[None, :] + offset
    interpolated = np.interp(grid.ravel(), (recall + offset).ravel(), precision.ravel()).reshape(grid.shape)
    interpolated[RECALL_GRID[None, :] > recall[:, -1:]] = 0.0  # beyond the highest recall reached
    above = np.clip(interpolated[:, FIRST_POINT:] - MIN_PRECISION, 0.0, None)
    return np.where(num_gt > 0, above.mean(axis=1) / (1.0 - MIN_PRECISION), np.nan)


def detection_scores(matches: dict[str, ClassMatches], thresholds: Sequence[float] = THRESHOLDS) -> dict:
    """The result of :func:`evaluate_detections` from each class's pooled matches (class order kept):
    a class without GT is excluded."""
    per_class: dict[str, dict] = {}
    excluded = []
    for name, pooled in matches.items():
        if pooled.num_gt == 0:
            excluded.append(name)
            continue
        entry: dict = {"num_gt": pooled.num_gt}
        aps = []
        for t, threshold in enumerate(thresholds):
            matching = pooled.at(t)
            ap = average_precision(matching.precision, matching.recall)
            entry[f"AP@{threshold:g}"] = ap
            aps.append(ap)
            if threshold == TP_THRESHOLD:
                entry["ATE"], entry["ASE"], entry["AOE"] = (float(e) for e in tp_errors(matching))
        entry["AP"] = float(np.mean(aps))
        per_class[name] = entry
    summary: dict = {"mAP": None, "mATE": None, "mASE": None, "mAOE": None}
    if per_class:
        summary["mAP"] = float(np.mean([e["AP"] for e in per_class.values()]))
        if TP_THRESHOLD in thresholds:
            for key in ("ATE", "ASE", "AOE"):
                summary[f"m{key}"] = float(np.mean([e[key] for e in per_class.values()]))
    return {**summary, "classes": per_class, "excluded_classes": excluded}
