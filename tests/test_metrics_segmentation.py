"""FIERY-style BEV instance segmentation metrics on small maps whose figures are worked out by hand."""

from __future__ import annotations

import numpy as np
import pytest

from rsdfm.data.config import GridConfig
from rsdfm.metrics.segmentation import SegmentationMetric, central_half

# A 4 × 6 GT with two vehicles: A (id 1, 4 cells) and B (id 2, 2 cells).
GT = np.array(
    [
        [1, 1, 0, 0, 0, 0],
        [1, 1, 0, 0, 2, 2],
        [0, 0, 0, 0, 0, 0],
        [0, 0, 0, 0, 0, 0],
    ]
)


def scores(pred: np.ndarray, gt: np.ndarray, **kwargs: np.ndarray) -> dict[str, float]:
    metric = SegmentationMetric()
    metric.update(pred, gt, **kwargs)
    return metric.compute()


def test_perfect_prediction_with_other_ids_scores_one() -> None:
    pred = np.where(GT == 1, 7, np.where(GT == 2, 3, 0))
    assert scores(pred, GT) == pytest.approx({"IoU": 1.0, "PQ": 1.0, "SQ": 1.0, "RQ": 1.0})


def test_missed_instance() -> None:
    # TP = 1 (IoU 1), FN = 1: PQ = RQ = 1 / (1 + 1/2) = 2/3, SQ = 1; cells: 4 of the 6 GT cells.
    pred = np.where(GT == 1, 1, 0)
    assert scores(pred, GT) == pytest.approx({"IoU": 4 / 6, "PQ": 2 / 3, "SQ": 1.0, "RQ": 2 / 3})


def test_false_instance() -> None:
    # Both GT found exactly, plus a 3-cell prediction on background: TP = 2, FP = 1.
    # PQ = RQ = 2 / (2 + 1/2) = 0.8, SQ = 1; cells: 6 / (6 + 3).
    pred = GT.copy()
    pred[3, 0:3] = 5
    assert scores(pred, GT) == pytest.approx({"IoU": 6 / 9, "PQ": 0.8, "SQ": 1.0, "RQ": 0.8})


def test_split_instance_matches_its_larger_part_only() -> None:
    # One 6-cell GT covered by a 4-cell and a 2-cell prediction: IoU 4/6 (a TP) and 2/6 (an FP).
    # PQ = (2/3) / (1 + 1/2) = 4/9, SQ = 2/3, RQ = 2/3; every GT cell is predicted foreground: IoU 1.
    gt = np.array([[1, 1, 1], [1, 1, 1]])
    pred = np.array([[4, 4, 9], [4, 4, 9]])
    assert scores(pred, gt) == pytest.approx({"IoU": 1.0, "PQ": 4 / 9, "SQ": 2 / 3, "RQ": 2 / 3})


def test_iou_of_exactly_one_half_is_no_match() -> None:
    # Two halves of a 4-cell GT: IoU 0.5 each is not > 0.5, so FN = 1, FP = 2 and nothing matches.
    gt = np.array([[1, 1], [1, 1]])
    pred = np.array([[1, 1], [2, 2]])
    assert scores(pred, gt) == pytest.approx({"IoU": 1.0, "PQ": 0.0, "SQ": 0.0, "RQ": 0.0})


def test_empty_gt_and_empty_prediction() -> None:
    empty = np.zeros_like(GT)
    zero = {"IoU": 0.0, "PQ": 0.0, "SQ": 0.0, "RQ": 0.0}
    assert scores(GT, empty) == zero  # only false positives
    assert scores(empty, GT) == zero  # only false negatives
    metric = SegmentationMetric()
    metric.update(empty, empty)
    assert metric.compute() == zero  # nothing to count: FIERY's 0
    counts = metric.counts
    assert [int(c.sum()) for c in (counts.true_positive, counts.false_positive, counts.union)] == [0, 0, 0]


def test_counts_are_pooled_over_frames_before_dividing() -> None:
    # Frame 1: A found exactly (PQ 1). Frame 2: three 1-cell GT, none predicted (PQ 0). The mean of the
    # per-frame PQ would be 1/2; pooled, TP = 1, FN = 3: PQ = 1 / (1 + 3/2) = 0.4. Cells: 4 / (4 + 3).
    first_gt = np.where(GT == 1, 1, 0)
    second_gt = np.zeros_like(GT)
    second_gt[3, [0, 2, 4]] = [1, 2, 3]
    expected = {"IoU": 4 / 7, "PQ": 0.4, "SQ": 1.0, "RQ": 0.4}
    pred = np.stack([first_gt, np.zeros_like(GT)])
    gt = np.stack([first_gt, second_gt])
    one_call = SegmentationMetric()
    one_call.update(pred, gt)  # [frames, Y, X]
    assert one_call.compute() == pytest.approx(expected)
    per_frame = SegmentationMetric()
    for p, g in zip(pred, gt, strict=True):
        per_frame.update(p, g)
    assert per_frame.compute() == pytest.approx(expected)


def test_a_match_needs_the_same_class() -> None:
    # Classes vehicle (1) and pedestrian (2). GT: a vehicle (id 1) and a pedestrian (id 2). The prediction
    # puts a pedestrian on the vehicle's cells (3 pedestrian cells and 1 vehicle cell: the majority says
    # pedestrian) and finds the pedestrian exactly.
    # vehicle: FN = 1, TP = 0 → 0; cells: 1 / 4. pedestrian: TP = 1, FP = 1 → PQ = RQ = 2/3, SQ = 1;
    # cells: 2 / (2 + 3).
    gt_semantic = np.where(GT == 1, 1, np.where(GT == 2, 2, 0))
    pred_semantic = gt_semantic.copy()
    pred_semantic[0:2, 0:2] = [[2, 2], [2, 1]]
    metric = SegmentationMetric(("vehicle", "pedestrian"))
    metric.update(GT, GT, pred_semantic, gt_semantic)
    per_class = metric.per_class()
    assert per_class["vehicle"] == pytest.approx({"IoU": 0.25, "PQ": 0.0, "SQ": 0.0, "RQ": 0.0})
    assert per_class["pedestrian"] == pytest.approx({"IoU": 0.4, "PQ": 2 / 3, "SQ": 1.0, "RQ": 2 / 3})
    assert metric.compute() == pytest.approx({"IoU": 0.325, "PQ": 1 / 3, "SQ": 0.5, "RQ": 1 / 3})


def test_void_cells_are_left_out_of_every_count() -> None:
    # The prediction covers 2 of A's 4 cells (IoU 1/2: no match); with the other 2 void, IoU is 1. A second
    # prediction lies entirely in void and is not a false positive. B is found exactly.
    pred = np.where(GT == 2, 2, 0)
    pred[0, 0:2] = 1
    pred[3, 5] = 8
    void = np.zeros(GT.shape, bool)
    void[1, 0:2] = void[3, 5] = True
    # Without void: TP = 1 (B), FN = 1 (A), FP = 2: PQ = 1 / (1 + 1/2 + 1) = 0.4; cells: 4 / (6 + 5 − 4).
    assert scores(pred, GT) == pytest.approx({"IoU": 4 / 7, "PQ": 0.4, "SQ": 1.0, "RQ": 0.4})
    assert scores(pred, GT, void=void) == pytest.approx({"IoU": 1.0, "PQ": 1.0, "SQ": 1.0, "RQ": 1.0})


def test_central_half_is_the_short_range_window() -> None:
    maps = np.arange(2 * 8 * 8).reshape(2, 8, 8)
    assert np.array_equal(central_half(maps), maps[:, 2:6, 2:6])
    for config in (GridConfig(), GridConfig(resolution=5.0)):  # 200 × 200 (paper) and 30 × 30 (tiny)
        grid = np.arange(config.long_grid.height * config.long_grid.width).reshape(config.long_grid.shape)
        assert np.array_equal(central_half(grid), config.short_range(grid))


def test_a_cropped_accumulator_counts_the_central_window_only() -> None:
    # 8 × 8: an exact instance inside the central 4 × 4 window and a missed one outside it.
    gt = np.zeros((8, 8), np.int64)
    gt[3:5, 3:5] = 1
    gt[0, 0:2] = 2
    pred = np.where(gt == 1, 1, 0)
    short = SegmentationMetric(crop=central_half)
    short.update(pred, gt)
    assert short.compute() == pytest.approx({"IoU": 1.0, "PQ": 1.0, "SQ": 1.0, "RQ": 1.0})
    assert scores(pred, gt)["PQ"] == pytest.approx(2 / 3)


@pytest.mark.parametrize(
    ("pred", "gt", "kwargs", "message"),
    [
        (GT[:, :5], GT, {}, "shape"),
        (-GT, GT, {}, "negative"),
        (GT.astype(float), GT, {}, "integer"),
        (GT, GT, {"gt_semantic": 2 * (GT > 0)}, "classes outside"),
        (GT, GT, {"pred_semantic": np.zeros_like(GT)}, "background"),
        (GT, GT, {"void": np.zeros_like(GT)}, "boolean"),
    ],
)
def test_bad_maps_raise(pred: np.ndarray, gt: np.ndarray, kwargs: dict, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        SegmentationMetric().update(pred, gt, **kwargs)
