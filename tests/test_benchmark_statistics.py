"""`rsdfm.benchmark.statistics` on synthetic records whose answers are known: the bootstrap recomputes
the pooled metric (not a mean of per-scene ratios) and reproduces the evaluation's numbers, paired
differences cancel what two rows share, and the plateau test reads a validation curve."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from rsdfm.benchmark import statistics
from rsdfm.benchmark.statistics import (
    SceneState,
    add_statistics,
    convergence,
    figures,
    sample_sd,
    verdict,
)
from rsdfm.data.config import CLASSES
from rsdfm.metrics.detection import THRESHOLDS, EgoFrame, evaluate_detections, frame_matches
from rsdfm.metrics.segmentation import PanopticCounts
from rsdfm.train.evaluation import scene_records


def counts(tp: int, iou_sum: float, fp: int = 0, fn: int = 0) -> dict[str, list[float]]:
    """One class's panoptic counts as a per-scene record (cell IoU: half the cells overlap)."""
    record = PanopticCounts(1)
    record.true_positive[:] = tp
    record.iou_sum[:] = iou_sum
    record.false_positive[:] = fp
    record.false_negative[:] = fn
    record.intersection[:] = 5
    record.union[:] = 10
    return record.to_dict()


def no_detections() -> dict[str, dict[str, Any]]:
    return {name: {"num_gt": 0, "bins": [], "count": [], "tp": [[]] * len(THRESHOLDS)} for name in CLASSES}


def test_the_bootstrap_pools_counts_and_does_not_average_per_scene_ratios() -> None:
    # Scene a: one object at IoU 0.9 (PQ 0.9); scene b: nine at 0.5 (PQ 0.5). Pooled: 5.4 / 10 = 0.54;
    # the mean of the two per-scene PQs would be 0.7.
    state = SceneState.of(
        {
            "a": {"det": no_detections(), "seg": counts(1, 0.9)},
            "b": {"det": no_detections(), "seg": counts(9, 4.5)},
        }
    )
    # Each row of copies one draw: both once; b twice, a not (9.0 / 18); a twice beside b (6.3 / 11, again
    # not the mean of the drawn scenes' ratios, 0.767).
    pq = state.scores(np.array([[1, 1], [0, 2], [2, 1]]))["seg", "PQ"]
    assert pq == pytest.approx([0.54, 0.5, 6.3 / 11])


def random_frames(rng: np.random.Generator, n: int) -> list[EgoFrame]:
    """Frames of GT boxes of every class and noisy predictions of them plus spurious ones; the scores
    continuous (no ties)."""
    frames = []
    for _ in range(n):
        m = int(rng.integers(2, 7))
        gt = np.zeros((m, 9))
        gt[:, :2] = rng.uniform(-70, 70, (m, 2))
        gt[:, 3:6] = rng.uniform(1, 4, (m, 3))
        gt[:, 6] = rng.uniform(-np.pi, np.pi, m)
        gt_labels = rng.integers(0, len(CLASSES), m)
        k = m + 3
        pred = np.concatenate([gt, np.zeros((3, 9))])
        pred[:, :2] += rng.normal(0, 1.2, (k, 2))
        pred[m:, :2] = rng.uniform(-70, 70, (3, 2))
        pred[m:, 3:6] = 2.0
        pred[:, 6] += rng.normal(0, 0.3, k)
        labels = np.concatenate([gt_labels, rng.integers(0, len(CLASSES), 3)])
        frames.append(EgoFrame(pred, rng.uniform(0.05, 1, k), labels, gt, gt_labels))
    return frames


def test_scene_records_reproduce_the_pooled_detection_metrics_and_their_resampling() -> None:
    rng = np.random.default_rng(3)
    scenes = {name: random_frames(rng, 4) for name in ("s0", "s1", "s2")}
    frames = [frame for group in scenes.values() for frame in group]
    frame_scenes = [name for name, group in scenes.items() for _ in group]
    records = json.loads(json.dumps(scene_records(frame_matches(frames, CLASSES), frame_scenes, {})))
    state = SceneState.of(records)
    every = figures(evaluate_detections(frames, CLASSES))
    assert every["det", "mAP"] is not None and 0.05 < every["det", "mAP"] < 0.95
    # Each scene once, then s0 twice and s2 once: the pooled metric of those frames, copies included.
    found = state.scores(np.array([[1, 1, 1], [2, 0, 1]]))["det", "mAP"]
    drawn = figures(evaluate_detections(scenes["s0"] * 2 + scenes["s2"], CLASSES))
    assert found == pytest.approx([every["det", "mAP"], drawn["det", "mAP"]], abs=1e-3)
    assert abs(found[1] - found[0]) > 0.01


def write_row(
    out: Path, name: str, seeds: list[int], per_scene: dict[int, dict[str, Any]], pq: dict[int, float]
) -> dict[str, Any]:
    """A RESULT whose runs' eval JSONs (written under ``out``) hold ``per_scene[seed]`` (one record per
    scene, the same in both scopes) and score ``pq[seed]``."""
    runs = []
    for seed in seeds:
        path = out / "cells" / f"{name}{seed}" / "eval-f32.json"
        path.parent.mkdir(parents=True)
        scopes = {scope: per_scene[seed] for scope in ("long", "short")}
        path.write_text(json.dumps({"per_scene": {"rsdfm": scopes}}))
        scores = {"mAP": None, "seg": {"PQ": pq[seed]}}
        runs.append(
            {
                "seed": seed,
                "cell": f"{name}{seed}",
                "evaluation": str(path.relative_to(out)),
                "mode": "rsdfm",
                "long": scores,
                "short": scores,
            }
        )
    mean = {"mAP": None, "seg": {"PQ": float(np.mean(list(pq.values())))}}
    return {"row": name, "seeds": seeds, "runs": runs, "long": mean, "short": mean}


def seg_row(rng: np.random.Generator, offset: float) -> tuple[dict[int, dict[str, Any]], dict[int, float]]:
    """Three seeds × eight scenes of counts whose pooled PQ is a base one plus ``offset`` on any draw of
    the scenes: each scene's ΣIoU is its base one plus ``offset`` × its denominator (TP, no FP/FN)."""
    per_scene, pq = {}, {}
    for seed in range(3):
        tp = rng.integers(1, 20, 8)
        quality = rng.uniform(0.3, 0.7, 8)
        per_scene[seed] = {
            f"scene{s}": {
                "det": no_detections(),
                "seg": counts(int(tp[s]), float(tp[s] * (quality[s] + offset))),
            }
            for s in range(8)
        }
        pq[seed] = float((tp * (quality + offset)).sum() / tp.sum())
    return per_scene, pq


@pytest.fixture
def few_replicates(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(statistics, "REPLICATES", 200)


@pytest.mark.usefixtures("few_replicates")
def test_paired_differences_cancel_what_the_rows_share(tmp_path: Path) -> None:
    base, base_pq = seg_row(np.random.default_rng(5), 0.0)
    shifted, shifted_pq = seg_row(np.random.default_rng(5), 0.1)  # the same draws: base + 0.1 everywhere
    document = {
        "methods": {
            "rsdfm": write_row(tmp_path, "rsdfm", [0, 1, 2], base, base_pq),
            "same": write_row(tmp_path, "same", [0, 1, 2], base, base_pq),
            "better": write_row(tmp_path, "better", [0, 1, 2], shifted, shifted_pq),
        }
    }
    found = add_statistics(document, tmp_path)["methods"]
    assert "sd" not in document["methods"]["rsdfm"]  # the caller's document is not changed
    low, high = found["rsdfm"]["ci95"]["long"]["seg"]["PQ"]
    assert low < found["rsdfm"]["long"]["seg"]["PQ"] < high and high - low > 0.02  # seeds and scenes vary
    assert found["rsdfm"]["paired_vs_rsdfm"] is None
    same = found["same"]["paired_vs_rsdfm"]["long"]["seg"]["PQ"]
    assert same == {"mean": 0.0, "ci95": [0.0, 0.0]} and verdict(same) == "not distinguishable"
    better = found["better"]["paired_vs_rsdfm"]["long"]["seg"]["PQ"]
    assert better["mean"] == pytest.approx(0.1)
    assert better["ci95"] == pytest.approx([0.1, 0.1], abs=1e-9) and verdict(better) == "higher"
    # Unpaired, the two rows' intervals overlap: only the pairing tells them apart.
    assert found["better"]["ci95"]["long"]["seg"]["PQ"][0] < high
    assert found["better"]["sd"]["long"]["seg"]["PQ"] == pytest.approx(sample_sd(list(shifted_pq.values())))
    assert found["better"]["paired_vs_rsdfm"]["seeds"] == [0, 1, 2]


def test_a_row_without_per_scene_records_keeps_its_sd_and_has_no_interval(tmp_path: Path) -> None:
    scores = [{"mAP": value} for value in (0.1, 0.2, 0.3)]
    old = {
        "runs": [{"seed": seed, "cell": "x", "long": s, "short": s} for seed, s in enumerate(scores)],
        "long": {"mAP": 0.2},
        "short": {"mAP": 0.2},
    }
    found = add_statistics({"methods": {"rsdfm": old}}, tmp_path)["methods"]["rsdfm"]
    assert found["sd"]["long"]["mAP"] == pytest.approx(0.1)
    assert found["ci95"] is None and found["paired_vs_rsdfm"] is None
    assert found["runs"][0]["convergence"] is None  # no cell log either


def write_log(path: Path, values: list[float]) -> Path:
    lines = ["time,epoch,step,lr,loss,val_rsdfm_mAP,val_no_collab_mAP"]
    for k, value in enumerate(values):
        lines.append(f"1.0,{k},{(k + 1) * 50},0.001,1.0,,")  # a training row: no validation
        lines.append(f"2.0,{k + 1},{(k + 1) * 100},,,{value},0.01")
    path.write_text("\n".join(lines) + "\n")
    return path


def test_a_curve_is_converged_when_its_last_three_points_are_within_five_percent(tmp_path: Path) -> None:
    flat = convergence(write_log(tmp_path / "flat.csv", [0.05, 0.2, 0.30, 0.31, 0.305]), "rsdfm")
    assert flat is not None and flat["converged"] and flat["points"] == 5
    assert flat["curve"]["step"] == [100, 200, 300, 400, 500] and flat["curve"]["mAP"][1] == 0.2
    assert flat["spread"]["mAP"] == pytest.approx(0.005 / 0.305)
    assert flat["slope_per_1k_steps"]["mAP"] == pytest.approx(0.025 / 0.305)
    rising = convergence(write_log(tmp_path / "rising.csv", [0.1, 0.2, 0.3]), "rsdfm")
    assert rising is not None and not rising["converged"]
    assert rising["spread"]["mAP"] == pytest.approx(0.5)
    short = convergence(write_log(tmp_path / "short.csv", [0.3, 0.3]), "rsdfm")
    assert short is not None and not short["converged"] and short["spread"] == {}
    # The row's own mode: the no_collab curve is flat at 0.01.
    alone = convergence(tmp_path / "rising.csv", "no_collab")
    assert alone is not None and alone["converged"]


@pytest.mark.timeout(600)  # two evaluations of a three-task model: a minute, several on a loaded machine
def test_an_evaluation_s_scene_records_give_back_its_pooled_numbers() -> None:
    """An untrained three-task model on the tiny val split: the records of ``evaluate(per_scene=True)``
    pooled over every scene once are its segmentation and prediction figures exactly and its mAP up to
    ties within a score bin; asking for them changes no number."""
    import torch

    from conftest import TINY_DATA
    from rsdfm.config import load_config
    from rsdfm.data import make_dataset
    from rsdfm.models import build_model
    from rsdfm.train.evaluation import evaluate
    from rsdfm.train.trainer import make_loader

    config = load_config("tiny-tasks")
    torch.manual_seed(0)
    model = build_model(config).eval()
    loader = make_loader(make_dataset(config, TINY_DATA, "val"), config)
    result = evaluate(model, loader, config, progress=False, max_batches=1, per_scene=True)
    plain = evaluate(model, loader, config, progress=False, max_batches=1)
    assert plain["methods"] == result["methods"] and "per_scene" not in plain
    records = json.loads(json.dumps(result["per_scene"]))
    for mode, scopes in records.items():
        for scope, by_scene in scopes.items():
            state = SceneState.of(by_scene)
            pooled = {
                key: float(value[0]) for key, value in state.scores(np.ones((1, len(state.scenes)))).items()
            }
            expected = figures(result["methods"][mode][scope])
            for task, key in pooled:
                tolerance = 1e-3 if task == "det" else 1e-12
                assert pooled[task, key] == pytest.approx(expected[task, key] or 0.0, abs=tolerance), (
                    mode,
                    scope,
                    key,
                )
