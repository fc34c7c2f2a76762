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


# --- TP errors and score order as the nuScenes devkit computes them -------------------------------------


def test_tp_errors_are_the_devkit_mean_over_recall_not_the_plain_mean() -> None:
    # 4 GT; TPs 0.2 m off (score 0.9) and 1.0 m off (score 0.5): recall 0.25, 0.5; plain mean ATE 0.6.
    # The score at recall point k/100: 0.9 up to k = 25, then linear to 0.5 at k = 50, 0 beyond. The running
    # mean (0.2, then 0.6) read at that score: 0.2 for k ≤ 25, 0.2 + 0.016 (k − 25) for 25 < k ≤ 50.
    # Over k = 11..50: (15 · 0.2 + Σ_{j=1..25} (0.2 + 0.016 j)) / 40 = (3 + 5 + 5.2) / 40 = 0.33.
    gts = [(box(x, 0), 0) for x in (0, 10, 20, 30)]
    f = frame([(box(0.2, 0), 0.9, 0), (box(11.0, 0), 0.5, 0)], gts)
    vehicle = evaluate_detections([f], CLASSES)["classes"]["vehicle"]
    assert vehicle["ATE"] == pytest.approx(0.33)
    assert (vehicle["ASE"], vehicle["AOE"]) == pytest.approx((0.0, 0.0))


def test_highest_recall_at_most_one_tenth_scores_one() -> None:
    # 10 GT, one TP 0.3 m off: recall 0.1 is not above 0.1, so every error is 1 (the plain mean: 0.3).
    gts = [(box(10.0 * k, 0), 0) for k in range(10)]
    one = evaluate_detections([frame([(box(0.3, 0), 0.9, 0)], gts)], CLASSES)
    assert (one["mATE"], one["mASE"], one["mAOE"]) == (1.0, 1.0, 1.0)
    # Two TPs, both 0.3 m off: recall 0.2 reaches the recall points 0.11..0.2, all at 0.3.
    two = evaluate_detections([frame([(box(0.3, 0), 0.9, 0), (box(10.3, 0), 0.8, 0)], gts)], CLASSES)
    assert two["mATE"] == pytest.approx(0.3)


def test_score_ties_go_from_the_last_prediction_to_the_first() -> None:
    # One GT; two predictions with the same score, 0.3 m and 1.5 m off. The devkit takes the later one (1.5 m)
    # first: at 2 m it is the TP (ATE 1.5) and the nearer one an FP; at 0.5 m it is an FP ranked above the TP,
    # AP 0.2 (as a false positive ranked first). Taking ties in input order would give ATE 0.3 and AP 1.
    f = frame([(box(0.3, 0), 0.8, 0), (box(1.5, 0), 0.8, 0)], [(box(0, 0), 0)])
    vehicle = evaluate_detections([f], CLASSES)["classes"]["vehicle"]
    assert vehicle["ATE"] == pytest.approx(1.5)
    assert vehicle["AP@0.5"] == pytest.approx(0.2)
    # Across frames: the later frame's prediction comes first.
    a = frame([(box(0.3, 0), 0.8, 0)], [(box(0, 0), 0)])
    b = frame([(box(1.5, 0), 0.8, 0)], [(box(0, 0), 0)])
    assert match_class([a, b], 0, 2.0).errors[:, 0] == pytest.approx([1.5, 0.3])


def devkit_class_metrics(frames: list[EgoFrame], label: int, dist_th: float) -> tuple[float, list[float]]:
    """AP and (ATE, ASE, AOE) of one class, transcribed from the devkit's accumulate / calc_ap / calc_tp."""
    npos = sum(int((f.gt_labels == label).sum()) for f in frames)
    preds = [
        (float(f.pred_scores[k]), s, f.pred_boxes[k])
        for s, f in enumerate(frames)
        for k in range(len(f.pred_scores))
        if f.pred_labels[k] == label
    ]
    confs = [p[0] for p in preds]
    sortind = [i for (v, i) in sorted((v, i) for (i, v) in enumerate(confs))][::-1]
    tp, fp, conf, taken = [], [], [], set()
    errs: dict[str, list[float]] = {"trans": [], "scale": [], "orient": [], "conf": []}
    for ind in sortind:
        score, s, pred = preds[ind]
        min_dist, match = np.inf, None
        for g, (gt, gt_label) in enumerate(zip(frames[s].gt_boxes, frames[s].gt_labels, strict=True)):
            if gt_label == label and (s, g) not in taken:
                d = float(np.linalg.norm(gt[:2] - pred[:2]))
                if d < min_dist:
                    min_dist, match = d, g
        if min_dist < dist_th:
            taken.add((s, match))
            gt = frames[s].gt_boxes[match]
            tp.append(1)
            fp.append(0)
            inter = np.prod(np.minimum(gt[3:6], pred[3:6]))
            diff = (pred[6] - gt[6] + np.pi) % (2 * np.pi) - np.pi
            errs["trans"].append(min_dist)
            errs["scale"].append(1 - inter / (np.prod(gt[3:6]) + np.prod(pred[3:6]) - inter))
            errs["orient"].append(abs(diff))
            errs["conf"].append(score)
        else:
            tp.append(0)
            fp.append(1)
        conf.append(score)
    if not errs["trans"]:
        return 0.0, [1.0, 1.0, 1.0]
    tp_c, fp_c = np.cumsum(tp).astype(float), np.cumsum(fp).astype(float)
    rec_interp = np.linspace(0, 1, 101)
    prec = np.interp(rec_interp, tp_c / float(npos), tp_c / (fp_c + tp_c), right=0)
    conf_i = np.interp(rec_interp, tp_c / float(npos), np.array(conf), right=0)
    ap = float(np.mean(np.clip(prec[11:] - 0.1, 0, None))) / 0.9
    non_zero = np.nonzero(conf_i)[0]
    last_ind = non_zero[-1] if len(non_zero) else 0
    errors = []
    for key in ("trans", "scale", "orient"):
        x = np.array(errs[key])
        tmp = np.cumsum(x) / np.arange(1, len(x) + 1)
        curve = np.interp(conf_i[::-1], np.array(errs["conf"])[::-1], tmp[::-1])[::-1]
        errors.append(1.0 if last_ind < 11 else float(np.mean(curve[11 : last_ind + 1])))
    return ap, errors


def random_boxes(rng: np.random.Generator, n: int) -> np.ndarray:
    """``[n, 9]`` boxes anywhere in ±40 m, of any size up to 5 m and any heading."""
    centres, sizes = rng.uniform(-40, 40, (n, 2)), rng.uniform(0.5, 5, (n, 3))
    return np.column_stack([centres, np.full(n, 0.8), sizes, rng.uniform(-np.pi, np.pi, n), np.zeros((n, 2))])


def random_frames(rng: np.random.Generator, n_frames: int) -> list[EgoFrame]:
    """Frames of 3-class GT and noisy, partly false predictions whose scores tie often (one decimal)."""
    frames = []
    for _ in range(n_frames):
        gt = random_boxes(rng, int(rng.integers(0, 8)))
        gt_labels = rng.integers(0, 3, len(gt))
        kept = rng.random(len(gt)) < 0.7
        pred = gt[kept].copy()
        pred[:, :2] += rng.normal(0, 1.0, (len(pred), 2))
        pred[:, 3:6] *= rng.uniform(0.7, 1.3, (len(pred), 3))
        pred[:, 6] += rng.normal(0, 0.5, len(pred))
        false = random_boxes(rng, int(rng.integers(0, 4)))
        boxes = np.concatenate([pred, false])
        labels = np.concatenate([gt_labels[kept], rng.integers(0, 3, len(false))]).astype(int)
        scores = np.round(rng.uniform(0.05, 1.0, len(boxes)), 1)
        frames.append(EgoFrame(boxes, scores, labels, gt, gt_labels.astype(int)))
    return frames


@pytest.mark.parametrize("seed", range(8))
def test_agrees_with_a_transcription_of_the_devkit(seed: int) -> None:
    frames = random_frames(np.random.default_rng(seed), n_frames=6)
    result = evaluate_detections(frames, CLASSES)
    for label, name in enumerate(CLASSES):
        if name in result["excluded_classes"]:
            continue
        entry = result["classes"][name]
        for threshold in (0.5, 1.0, 2.0, 4.0):
            ap, errors = devkit_class_metrics(frames, label, threshold)
            assert entry[f"AP@{threshold:g}"] == pytest.approx(ap, abs=1e-12)
            if threshold == 2.0:
                assert [entry["ATE"], entry["ASE"], entry["AOE"]] == pytest.approx(errors, abs=1e-12)
