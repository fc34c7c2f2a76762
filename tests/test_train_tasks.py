"""Training and evaluating every task at once: all losses finite and falling, a log column per term,
`rsdfm eval --json` with seg and pred in both ranges and modes, an exact resume of a multi-task run."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from conftest import TINY_DATA, checkpoint_weights, run_config_file
from rsdfm.cli import main
from rsdfm.config import load_config
from rsdfm.data import collate, make_dataset
from rsdfm.models import build_model
from rsdfm.models.postprocess import DecodedOutputs
from rsdfm.train.evaluation import TaskScores
from rsdfm.train.targets import ego_prediction_targets, ego_segmentation_targets
from rsdfm.train.trainer import LOSS_TERMS, training_loss


@pytest.fixture(scope="module")
def straight_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """An uninterrupted 2-epoch run of `tiny-tasks` on the fixture's train scene (10 keyframes)."""
    directory = tmp_path_factory.mktemp("tasks")
    out = directory / "run"
    config = run_config_file(directory, "tiny-tasks")
    assert main(["train", "--config", str(config), "--data", str(TINY_DATA), "--out", str(out)]) == 0
    return out


def test_every_loss_term_is_finite_and_falls_on_a_repeated_batch() -> None:
    config = load_config("tiny-tasks")
    torch.manual_seed(0)
    model = build_model(config).train()
    batch = collate([make_dataset(config, TINY_DATA, "train")[4]])
    optimizer = torch.optim.AdamW(model.parameters(), lr=3e-3)
    history = []
    for _ in range(8):
        losses = training_loss(model, model, batch, config)
        optimizer.zero_grad()
        losses["total"].backward()
        optimizer.step()
        history.append({name: value.item() for name, value in losses.items()})
    terms = [term for task in config.model.tasks for term in LOSS_TERMS[task]]
    assert set(history[0]) == {*terms, "total"}
    # Every task weighs 1 by default: the total is the sum of the terms.
    assert history[0]["total"] == pytest.approx(sum(history[0][t] for t in terms), rel=1e-5)
    for name in history[0]:
        assert all(math.isfinite(step[name]) for step in history), name
        assert history[-1][name] < history[0][name], name


def test_task_weights_scale_each_tasks_share_of_the_total() -> None:
    config = load_config("tiny-tasks", ("train.task_weights={det: 0.5, seg: 2.0, pred: 0.0}",))
    torch.manual_seed(0)
    model = build_model(config).eval()
    losses = training_loss(model, model, collate([make_dataset(config, TINY_DATA, "train")[4]]), config)
    det = losses["heatmap"] + losses["regression"]
    seg = losses["seg_segmentation"] + losses["seg_centerness"] + losses["seg_offset"]
    torch.testing.assert_close(losses["total"], 0.5 * det + 2.0 * seg)


def test_the_ground_truth_itself_scores_one_on_every_segmentation_and_prediction_metric() -> None:
    """The eval's wiring: outputs made from a batch's own targets score 1 in both ranges, however wrong the
    keyframes past the scene's end are (the last val keyframe: both future ones are past it)."""
    config = load_config("tiny-tasks")
    dataset = make_dataset(config, TINY_DATA, "val")
    batch = collate([dataset[len(dataset) - 1], dataset[4]])
    seg, pred = ego_segmentation_targets(batch), ego_prediction_targets(batch, config.data.past_frames)
    assert pred["valid"][:5].tolist() == [[True, False, False]] * 5 and pred["valid"][5:].all()
    assert seg["instance"].any() and pred["instance"][:, 1:].any()

    # The predicted foreground: the segmentation's at the present, the prediction's at the future.
    foreground = pred["segmentation"].clone()
    foreground[:, 0] = (seg["semantic"] > 0).long()
    future = pred["instance"].clone()
    future[~pred["valid"]] = 1  # past the scene's end: void, whatever is predicted

    def decoded(instances: torch.Tensor) -> list[DecodedOutputs]:
        """Every ego's decoded outputs: ``instances [B·N, Y, X]`` and the GT's other maps."""
        nothing = (
            np.zeros((0, 9)),
            np.zeros(0),
            np.zeros(0, np.int64),
            np.zeros(instances.shape[1:], np.float32),
        )
        return [
            DecodedOutputs(
                *nothing,
                instances=instances[e].numpy(),
                semantic=seg["semantic"][e].numpy(),
                future_instances=future[e].numpy(),
                future_foreground=foreground[e].numpy(),
            )
            for e in range(len(instances))
        ]

    scores = TaskScores(config)
    scores.add_segmentation(decoded(seg["instance"]), seg)
    scores.add_prediction(decoded(seg["instance"]), pred)
    for scope in ("long", "short"):
        assert scores.results(scope) == {
            "seg": {"IoU": 1.0, "PQ": 1.0, "SQ": 1.0, "RQ": 1.0},
            "pred": {"IoU": 1.0, "VPQ": 1.0},
        }
    # A missed instance in one present frame: PQ falls, by FIERY's pooled count.
    missed = seg["instance"].clone()
    missed[0] = 0
    partial = TaskScores(config)
    partial.add_segmentation(decoded(missed), seg)
    gt_instances = sum(len(ids.unique()) - 1 for ids in seg["instance"])
    first = len(seg["instance"][0].unique()) - 1
    assert 0 < first < gt_instances
    expected_pq = (gt_instances - first) / (gt_instances - first + first / 2)
    assert partial.results("long")["seg"]["PQ"] == pytest.approx(expected_pq)


@pytest.mark.slow
def test_the_log_has_a_column_per_term_and_validation_scores_every_task(straight_run: Path) -> None:
    with (straight_run / "log.csv").open() as f:
        rows = list(csv.DictReader(f))
    steps = [row for row in rows if row["loss"]]
    assert len(steps) == 20
    for term in (
        "heatmap",
        "seg_segmentation",
        "seg_centerness",
        "seg_offset",
        "pred_segmentation",
        "pred_flow",
    ):
        assert all(math.isfinite(float(row[term])) for row in steps), term
    validations = [row for row in rows if row["val_rsdfm_mAP"]]
    assert len(validations) == 2
    for row in validations:
        for key in ("mAP", "PQ", "VPQ"):
            assert 0 <= float(row[f"val_rsdfm_{key}"]) <= 1 and 0 <= float(row[f"val_no_collab_{key}"]) <= 1


@pytest.mark.slow
def test_eval_json_reports_every_task_in_both_ranges_and_modes(
    straight_run: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    report = tmp_path / "eval.json"
    checkpoint = straight_run / "checkpoints" / "last.pt"
    args = ["eval", "--checkpoint", str(checkpoint), "--data", str(TINY_DATA), "--json", str(report)]
    assert main([*args, "--max-samples", "3", "--no-timing"]) == 0
    methods = json.loads(report.read_text())["methods"]
    for mode in ("no_collab", "rsdfm"):
        for scope in ("long", "short"):
            result = methods[mode][scope]
            assert {"mAP", "mATE", "mASE", "mAOE", "classes"} <= set(result)
            assert set(result["seg"]) == {"IoU", "PQ", "SQ", "RQ"}
            assert set(result["pred"]) == {"IoU", "VPQ"}
            for value in (*result["seg"].values(), *result["pred"].values()):
                assert 0 <= value <= 1
    table = capsys.readouterr().out
    assert all(word in table for word in ("detection", "segmentation", "prediction", "VPQ", "RQ"))


@pytest.mark.slow
def test_resume_of_a_multi_task_run_continues_bit_for_bit(straight_run: Path, tmp_path: Path) -> None:
    resumed = tmp_path / "resumed"
    cut = run_config_file(tmp_path, "tiny-tasks", "cut", time_budget_minutes="1.0e-9")
    assert main(["train", "--config", str(cut), "--data", str(TINY_DATA), "--out", str(resumed)]) == 0
    assert torch.load(resumed / "checkpoints" / "last.pt", weights_only=True)["step"] == 1
    config = run_config_file(tmp_path, "tiny-tasks")
    assert (
        main(["train", "--config", str(config), "--data", str(TINY_DATA), "--out", str(resumed), "--resume"])
        == 0
    )
    a, b = (
        checkpoint_weights(straight_run / "checkpoints" / "last.pt"),
        checkpoint_weights(resumed / "checkpoints" / "last.pt"),
    )
    assert a.keys() == b.keys() and any(name.startswith("prediction_head") for name in a)
    for name in a:
        torch.testing.assert_close(a[name], b[name], rtol=0, atol=0, msg=name)
