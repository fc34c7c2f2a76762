"""FIERY / PowerBEV prediction metrics (IoU, temporally consistent VPQ) on sequences worked out by hand."""

from __future__ import annotations

import numpy as np
import pytest

from rsdfm.metrics.prediction import PredictionMetric
from rsdfm.metrics.segmentation import SegmentationMetric, central_half


def sequence(ids: list[int], shape: tuple[int, int] = (3, 4)) -> np.ndarray:
    """``[T, Y, X]``: one 2-cell object in the same place at every frame, with ``ids[t]`` (0: absent)."""
    maps = np.zeros((len(ids), *shape), np.int64)
    for t, k in enumerate(ids):
        maps[t, 1, 1:3] = k
    return maps


def vpq(pred: np.ndarray, gt: np.ndarray) -> float:
    metric = PredictionMetric()
    metric.update(pred, gt)
    return metric.compute()["VPQ"]


def test_perfect_sequence_scores_one() -> None:
    # TP = 3, ΣIoU = 3: VPQ = 1. (The paper's unnormalised sum over the 3 frames would be 3.)
    gt = sequence([5, 5, 5])
    metric = PredictionMetric()
    metric.update(sequence([2, 2, 2]), gt)
    assert metric.compute() == pytest.approx({"IoU": 1.0, "VPQ": 1.0})


def test_id_switch_costs_one_fn_and_one_fp_but_not_per_frame_pq() -> None:
    gt = sequence([5, 5, 5])
    pred = sequence([1, 1, 2])
    # t = 2 matches id 2 after id 1: TP = 2, FN = 1, FP = 1, ΣIoU = 2: VPQ = 2 / (2 + 1/2 + 1/2) = 2/3.
    assert vpq(pred, gt) == pytest.approx(2 / 3)
    per_frame = SegmentationMetric()
    per_frame.update(pred, gt)  # the same 3 frames, each on its own
    assert per_frame.compute()["PQ"] == pytest.approx(1.0)


def test_the_switched_id_is_remembered() -> None:
    # 1, 1, 2, 2: one switch at t = 2, then id 2 is consistent: TP = 3, FN = FP = 1: VPQ = 3 / 4.
    assert vpq(sequence([1, 1, 2, 2]), sequence([5, 5, 5, 5])) == pytest.approx(3 / 4)
    # 1, 2, 1: a switch at t = 1 and another back at t = 2: TP = 1, FN = FP = 2: VPQ = 1 / 3.
    assert vpq(sequence([1, 2, 1]), sequence([5, 5, 5])) == pytest.approx(1 / 3)


def test_a_missed_frame_keeps_the_last_match() -> None:
    gt = sequence([5, 5, 5])
    # 1, missed, 1: FN at t = 1, no switch at t = 2: TP = 2, FN = 1: VPQ = 2 / 2.5 = 0.8.
    assert vpq(sequence([1, 0, 1]), gt) == pytest.approx(0.8)
    # 1, missed, 2: FN at t = 1 and a switch at t = 2: TP = 1, FN = 2, FP = 1: VPQ = 1 / 2.5 = 0.4.
    assert vpq(sequence([1, 0, 2]), gt) == pytest.approx(0.4)


def test_each_sequence_starts_without_a_mapping() -> None:
    # The same GT id matched to id 1 in one sequence and to id 2 in the next is no switch.
    gt = np.stack([sequence([5, 5]), sequence([5, 5])])
    pred = np.stack([sequence([1, 1]), sequence([2, 2])])
    assert vpq(pred, gt) == pytest.approx(1.0)


def test_counts_are_pooled_over_sequences_before_dividing() -> None:
    # Sequence A perfect (VPQ 1), sequence B all missed (VPQ 0); mean 1/2, pooled TP = 2, FN = 2:
    # VPQ = 2 / (2 + 1) = 2/3. Cells: 4 of the 8 GT cells predicted, none spurious: IoU 1/2.
    gt = np.stack([sequence([5, 5]), sequence([7, 7])])
    pred = np.stack([sequence([1, 1]), sequence([0, 0])])
    metric = PredictionMetric()
    metric.update(pred, gt)
    assert metric.compute() == pytest.approx({"IoU": 0.5, "VPQ": 2 / 3})


def test_iou_over_present_and_future_frames() -> None:
    # t = 0 exact (2 of 2 cells); t = 1 the prediction adds a third cell (2 / 3) and, IoU 2/3 > 1/2,
    # still matches: cells 4 / 5; TP = 2, ΣIoU = 1 + 2/3: VPQ = 5/6.
    gt = sequence([5, 5])
    pred = sequence([1, 1])
    pred[1, 1, 3] = 1
    metric = PredictionMetric()
    metric.update(pred, gt)
    assert metric.compute() == pytest.approx({"IoU": 0.8, "VPQ": 5 / 6})


def test_short_range_crop_and_empty_sequences() -> None:
    # 8 × 8 frames: the object at rows 1, columns 1..2 lies outside the central 4 × 4 window.
    gt = sequence([5, 5], shape=(8, 8))
    short = PredictionMetric(crop=central_half)
    short.update(np.zeros_like(gt), gt)
    assert short.compute() == {"IoU": 0.0, "VPQ": 0.0}  # nothing in range: FIERY's 0
    assert vpq(np.zeros_like(gt), gt) == 0.0  # empty prediction: FN only
    assert vpq(gt, np.zeros_like(gt)) == 0.0  # empty GT: FP only


def test_a_single_frame_is_not_a_sequence() -> None:
    with pytest.raises(ValueError, match="at least 3 dimensions"):
        PredictionMetric().update(np.zeros((3, 4), np.int64), np.zeros((3, 4), np.int64))


# --- Agreement with FIERY's PanopticMetric --------------------------------------------------------------


def fiery_combine_mask(
    instance: np.ndarray, void: np.ndarray, n_classes: int, n_all_things: int
) -> tuple[np.ndarray, np.ndarray]:
    """FIERY's ``combine_mask`` over ``segmentation = instance > 0`` with void cells set to ``n_classes``:
    one id map ``[P]`` (0 void, 1 + class for stuff, ``id + n_classes`` for things) and each id's class."""
    segmentation = (instance > 0).astype(np.int64).ravel()
    segmentation[void.ravel()] = n_classes  # >= n_classes is void
    instance = instance.ravel()
    instance_mask, segmentation_mask = instance > 0, segmentation < n_classes
    instance = instance - 1 + n_classes
    to_class = -np.ones(n_all_things, np.int64)
    both = instance_mask & segmentation_mask
    to_class[instance[both]] = segmentation[both]
    to_class[:n_classes] = np.arange(n_classes)
    segmentation[instance_mask] = instance[instance_mask]
    segmentation += 1
    segmentation[~segmentation_mask] = 0
    return segmentation, to_class


def fiery_vehicle_counts(pred: np.ndarray, gt: np.ndarray, void: np.ndarray) -> tuple[int, int, int, float]:
    """(TP, FP, FN, ΣIoU) of the vehicle class over one sequence ``[T, Y, X]``, transcribed from FIERY's
    ``PanopticMetric(n_classes=2, temporally_consistent=True)``: one bincount of the combined id pairs,
    float32 IoU with its 1e-9, IoU > 0.5 and equal classes, the GT → prediction mapping kept over t."""
    n_classes, vehicle = 2, 1
    tp = fp = fn = 0
    iou_sum = 0.0
    unique_id_mapping: dict[int, int] = {}
    for pred_instance, gt_instance, void_t in zip(pred, gt, void, strict=True):
        n_all_things = int(max(pred_instance.max(), gt_instance.max())) + n_classes
        n_things_and_void = n_all_things + 1
        prediction, pred_to_cls = fiery_combine_mask(pred_instance, void_t, n_classes, n_all_things)
        target, target_to_cls = fiery_combine_mask(gt_instance, void_t, n_classes, n_all_things)
        conf = np.bincount(prediction + n_things_and_void * target, minlength=n_things_and_void**2)
        conf = conf.reshape(n_things_and_void, n_things_and_void)[1:, 1:]
        union = conf.sum(0)[None, :] + conf.sum(1)[:, None] - conf
        eps = np.float32(1e-9)
        iou = np.where(union > 0, (conf.astype(np.float32) + eps) / (union.astype(np.float32) + eps), 0)
        mapping = np.argwhere(iou > 0.5)
        mapping = mapping[pred_to_cls[mapping[:, 1]] == target_to_cls[mapping[:, 0]]]
        tp_mask = np.zeros(conf.shape, bool)
        tp_mask[mapping[:, 0], mapping[:, 1]] = True
        for target_id, pred_id in mapping:
            if pred_to_cls[pred_id] != vehicle:
                continue
            if target_id in unique_id_mapping and unique_id_mapping[target_id] != pred_id:
                fn, fp = fn + 1, fp + 1
            else:
                tp, iou_sum = tp + 1, iou_sum + float(iou[target_id, pred_id])
            unique_id_mapping[target_id] = pred_id
        for target_id in range(n_classes, n_all_things):
            if not tp_mask[target_id, n_classes:].any() and target_to_cls[target_id] == vehicle:
                fn += 1
        for pred_id in range(n_classes, n_all_things):
            unmatched = not tp_mask[n_classes:, pred_id].any()
            if unmatched and pred_to_cls[pred_id] == vehicle and (conf[:, pred_id] > 0).any():
                fp += 1
    return tp, fp, fn, iou_sum


def random_sequence(rng: np.random.Generator, frames: int = 4) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """GT boxes drifting over ``frames``, predictions that shift, resize, miss, invent and switch ids, and a
    sprinkle of void cells: ``(pred, gt, void)`` ``[T, 16, 16]``."""
    shape = (frames, 16, 16)
    gt, pred = np.zeros(shape, np.int64), np.zeros(shape, np.int64)
    objects = [(int(k), *rng.integers(0, 11, 2), *rng.integers(2, 5, 2)) for k in rng.choice(30, 4) + 1]
    pred_id = {k: int(rng.integers(1, 40)) for k, *_ in objects}
    for t in range(frames):
        for k, r, c, h, w in objects:
            r, c = r + t // 2, c + t
            gt[t, r : r + h, c : c + w] = k
            if rng.random() < 0.8:
                dr, dc, dh, dw = rng.choice([-1, 0, 0, 0, 0, 0, 0, 0, 1], 4)
                if rng.random() < 0.25:
                    pred_id[k] = int(rng.integers(1, 40))  # an ID switch (or a collision)
                pred[t, max(r + dr, 0) : r + dr + h + dh, max(c + dc, 0) : c + dc + w + dw] = pred_id[k]
        for _ in range(rng.integers(0, 3)):
            r, c = rng.integers(0, 15, 2)
            pred[t, r : r + 2, c : c + 2] = int(rng.integers(1, 40))
    return pred, gt, rng.random(shape) < 0.05


@pytest.mark.parametrize("seed", range(10))
def test_counts_agree_with_fiery(seed: int) -> None:
    pred, gt, void = random_sequence(np.random.default_rng(seed))
    prediction = PredictionMetric()
    prediction.update(pred, gt, void=void)
    counts = prediction.counts
    tp, fp, fn, iou_sum = fiery_vehicle_counts(pred, gt, void)
    assert (counts.true_positive[0], counts.false_positive[0], counts.false_negative[0]) == (tp, fp, fn)
    assert counts.iou_sum[0] == pytest.approx(iou_sum, rel=1e-6)
    # Frame by frame (FIERY's segmentation evaluation): a fresh mapping at every frame, so no ID switch.
    segmentation = SegmentationMetric()
    segmentation.update(pred, gt, void=void)
    frames = zip(pred, gt, void, strict=True)
    per_frame = np.array([fiery_vehicle_counts(p[None], g[None], v[None])[:3] for p, g, v in frames])
    s = segmentation.counts
    assert [s.true_positive[0], s.false_positive[0], s.false_negative[0]] == per_frame.sum(axis=0).tolist()
