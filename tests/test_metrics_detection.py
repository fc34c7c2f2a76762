"""nuScenes-style detection metrics on hand-built cases whose values are computed on paper."""

from __future__ import annotations

import math

import numpy as np
import pytest

from rsdfm.metrics.detection import EgoFrame, aligned_iou, average_precision, evaluate_detections, match_class

CLASSES = ("vehicle", "bicycle", "pedestrian")


def box(
    x: float, y: float, w: float = 2.0, length: float = 4.0, h: float = 1.5, yaw: float = 0.0
) -> list[float]:
    return [x, y, 0.8, w, length, h, yaw, 0.0, 0.0]


def frame(preds: list[tuple[list[float], float, int]], gts: list[tuple[list[float], int]]) -> EgoFrame:
    return EgoFrame(
        np.array([p[0] for p in preds], dtype=float).reshape(-1, 9),
        np.array([p[1] for p in preds], dtype=float),
        np.array([p[2] for p in preds], dtype=int),
        np.array([g[0] for g in gts], dtype=float).reshape(-1, 9),
        np.array([g[1] for g in gts], dtype=int),
    )


def test_perfect_detections_have_ap_one_and_zero_errors() -> None:
    f = frame([(box(0, 0), 0.9, 0), (box(10, 5), 0.8, 0)], [(box(0, 0), 0), (box(10, 5), 0)])
    result = evaluate_detections([f], CLASSES)
    assert result["mAP"] == pytest.approx(1.0)
    assert (result["mATE"], result["mASE"], result["mAOE"]) == pytest.approx((0.0, 0.0, 0.0))
    assert result["excluded_classes"] == ["bicycle", "pedestrian"]


def test_half_recall_gives_ap_four_ninths() -> None:
    # 4 GT, 2 true positives and no false positive: precision 1 up to recall 0.5, 0 beyond.
    # Of the 90 recall points above 0.1, the 40 up to 0.5 score 1 − 0.1: AP = 40 · 0.9 / 90 / 0.9 = 4/9.
    gts = [(box(x, 0), 0) for x in (0, 10, 20, 30)]
    f = frame([(box(0, 0), 0.9, 0), (box(10, 0), 0.8, 0)], gts)
    assert evaluate_detections([f], CLASSES)["mAP"] == pytest.approx(4 / 9)


def test_false_positive_ranked_first() -> None:
    # 1 GT; a false positive (0.9) above the true positive (0.8): (recall, precision) = (0, 0), (1, 0.5),
    # interpolated linearly to p(r) = r/2. AP = Σ_{k=20..100} (k/200 − 0.1) / 90 / 0.9 = 16.2 / 81 = 0.2.
    f = frame([(box(30, 30), 0.9, 0), (box(0, 0), 0.8, 0)], [(box(0, 0), 0)])
    assert evaluate_detections([f], CLASSES)["mAP"] == pytest.approx(0.2)


def test_distance_thresholds_and_tp_errors() -> None:
    # The prediction is 1.5 m off, 90° rotated, half as wide: a TP at 2 and 4 m, a miss at 0.5 and 1 m.
    f = frame([(box(1.5, 0, w=1.0, yaw=math.pi / 2), 0.7, 2)], [(box(0, 0), 2)])
    result = evaluate_detections([f], CLASSES)
    pedestrian = result["classes"]["pedestrian"]
    assert [pedestrian[f"AP@{t:g}"] for t in (0.5, 1.0, 2.0, 4.0)] == pytest.approx([0, 0, 1, 1])
    assert result["mAP"] == pytest.approx(0.5)
    assert pedestrian["ATE"] == pytest.approx(1.5)
    assert pedestrian["ASE"] == pytest.approx(0.5)  # IoU of 1×4×1.5 inside 2×4×1.5 = 0.5
    assert pedestrian["AOE"] == pytest.approx(math.pi / 2)


def test_greedy_matching_by_score_takes_the_nearest_free_gt() -> None:
    # Two GT 1 m apart; the higher-scored prediction sits on the second, so the lower-scored one, nearer to
    # the second, falls back to the first (still within 2 m).
    f = frame([(box(1.0, 0), 0.9, 0), (box(1.4, 0), 0.5, 0)], [(box(0, 0), 0), (box(1.0, 0), 0)])
    matching = match_class([f], 0, 2.0)
    assert matching.recall.tolist() == [0.5, 1.0]
    assert matching.errors[:, 0] == pytest.approx([0.0, 1.4])
    # At 0.5 m the second prediction is 0.4 m from a GT that is already taken, and 1.4 m from the other.
    assert match_class([f], 0, 0.5).recall.tolist() == [0.5, 0.5]


def test_matches_do_not_cross_frames_or_classes() -> None:
    a = frame([(box(0, 0), 0.9, 1)], [(box(0, 0), 0)])  # right place, wrong class
    b = frame([(box(0, 0), 0.8, 0)], [])  # right class, but the GT is in another frame
    result = evaluate_detections([a, b], CLASSES)
    assert result["classes"]["vehicle"]["AP"] == 0.0
    assert result["classes"]["vehicle"]["ATE"] == 1.0  # no TP: errors count as 1, as nuScenes
    assert result["excluded_classes"] == ["bicycle", "pedestrian"]


def test_short_scope_keeps_only_the_central_window() -> None:
    f = frame([(box(0, 0), 0.9, 0), (box(50, 0), 0.8, 0)], [(box(0, 0), 0), (box(50, 0), 0), (box(60, 0), 0)])
    assert evaluate_detections([f], CLASSES, half_extent=37.5)["mAP"] == pytest.approx(1.0)
    long = evaluate_detections([f], CLASSES, half_extent=75.0)
    assert long["classes"]["vehicle"]["num_gt"] == 3


def test_no_gt_at_all_excludes_every_class() -> None:
    result = evaluate_detections([frame([(box(0, 0), 0.9, 0)], [])], CLASSES)
    assert result["mAP"] is None and result["excluded_classes"] == list(CLASSES)


def test_building_blocks() -> None:
    assert aligned_iou(np.array([2.0, 4.0, 1.0]), np.array([2.0, 4.0, 1.0])) == pytest.approx(1.0)
    assert aligned_iou(np.array([1.0, 1.0, 1.0]), np.array([2.0, 2.0, 2.0])) == pytest.approx(1 / 8)
    assert average_precision(np.array([]), np.array([])) == 0.0
