"""`rsdfm bench session`: one agent's frame by stage, on each backend in a process of its own; the stages add
up to the frame (no wall-clock figure is asserted)."""

from __future__ import annotations

import json
import statistics
from pathlib import Path

import pytest

from conftest import save_untrained_checkpoint
from rsdfm.bench import session
from rsdfm.bench.session import StageClock

DETECTION_STAGES = {
    "encoder",
    "gbg",
    "gbg_index",
    "hlfdc",
    "encode",
    "sense_other",
    "decode",
    "warp",
    "fuse",
    "det_head",
    "det_decode",
    "perceive_other",
}
TASK_STAGES = {"seg_head", "pred_head", "seg_decode", "pred_decode"}
#: The onnx backend's: its two graphs instead of the modules.
ONNX_STAGES = {
    "gbg_index",
    "sense_graph",
    "encode",
    "sense_other",
    "decode",
    "warp",
    "perceive_graph",
    "det_decode",
    "seg_decode",
    "pred_decode",
    "perceive_other",
}


def bench(run_rsdfm, out: Path, *args: object) -> dict:
    result = run_rsdfm("bench", "session", "--quiet", "--json", out, *args)
    assert result.returncode == 0, result.stderr.decode()
    return json.loads(out.read_text())


def assert_stages_add_up(results: dict, frames: int) -> None:
    assert len(results["frames"]) == frames
    for frame in results["frames"]:
        stages = frame["stages_ms"]
        assert set(stages) == set(results["stages"])
        assert all(ms > 0 for ms in stages.values())
        assert sum(stages.values()) == pytest.approx(frame["total_ms"], rel=1e-9)
        assert frame["sense_ms"] + frame["perceive_ms"] == pytest.approx(frame["total_ms"], rel=1e-9)
        sensing = [ms for name, ms in stages.items() if results["stages"][name]["phase"] == "sense"]
        assert sum(sensing) == pytest.approx(frame["sense_ms"], rel=1e-9)
    totals = [frame["total_ms"] for frame in results["frames"]]
    assert results["total"]["median_ms"] == pytest.approx(statistics.median(totals))
    assert results["total"]["min_ms"] == pytest.approx(min(totals))
    assert results["total"]["ratio_to_target"] == pytest.approx(statistics.median(totals) / 150.0)
    assert sum(stage["mean_ms"] for stage in results["stages"].values()) == pytest.approx(
        results["total"]["mean_ms"]
    )
    assert sum(stage["share"] for stage in results["stages"].values()) == pytest.approx(1.0)
    assert results["gbg_index_share"] == results["stages"]["gbg_index"]["share"]


@pytest.mark.slow
def test_the_shipped_models_frame_on_new_keyframes(run_rsdfm, tmp_path: Path) -> None:
    results = bench(run_rsdfm, tmp_path / "bench.json", "--frames", "2")
    assert list(results["backends"]) == ["torch"]  # no export given: torch alone
    torch = results["backends"]["torch"]
    assert set(torch["stages"]) == DETECTION_STAGES | TASK_STAGES  # the shipped model has all three
    assert_stages_add_up(torch, frames=2)
    tokens = [frame["sample_token"] for frame in torch["frames"]]
    assert len(set(tokens)) == 2  # each timed frame a keyframe of its own
    workload = results["workload"]
    assert (workload["config"], workload["uav"], workload["peers"]) == ("cpu", 1, 4)
    assert (workload["quant"], workload["zstd_level"]) == ("int8", 1)  # the demo session's wire
    assert torch["threads"] == {"network": 1, "rayon": 1}
    assert torch["frameworks"] == ["timm", "torch"]
    assert [name for name in torch["stages"]] == [
        stage.name for stage in session.STAGES if stage.name in DETECTION_STAGES | TASK_STAGES
    ]


def test_a_model_with_segmentation_and_prediction_heads_times_them_too(run_rsdfm, tmp_path: Path) -> None:
    checkpoint = save_untrained_checkpoint(tmp_path / "tiny-tasks.pt", "tiny-tasks")
    results = bench(run_rsdfm, tmp_path / "bench.json", "--checkpoint", checkpoint, "--frames", "1")
    torch = results["backends"]["torch"]
    assert set(torch["stages"]) == DETECTION_STAGES | TASK_STAGES
    assert results["workload"]["tasks"] == ["det", "seg", "pred"]
    assert_stages_add_up(torch, frames=1)
    assert torch["start_to_first_frame_s"] > 0 and torch["peak_rss_mb"] > 0


@pytest.mark.slow
@pytest.mark.timeout(1200)
def test_both_backends_side_by_side_the_onnx_one_without_torch(run_rsdfm, tmp_path: Path) -> None:
    checkpoint = save_untrained_checkpoint(tmp_path / "tiny-tasks.pt", "tiny-tasks")
    assert run_rsdfm("export", checkpoint, "--onnx", tmp_path / "onnx", "--quiet").returncode == 0
    results = bench(
        run_rsdfm,
        tmp_path / "bench.json",
        "--checkpoint",
        checkpoint,
        "--onnx",
        tmp_path / "onnx",
        "--frames",
        "1",
    )
    assert list(results["backends"]) == ["torch", "onnx"]
    onnx = results["backends"]["onnx"]
    assert set(onnx["stages"]) == ONNX_STAGES
    assert_stages_add_up(onnx, frames=1)
    assert onnx["frameworks"] == ["onnxruntime"]
    assert [frame["sample_token"] for frame in onnx["frames"]] == [
        frame["sample_token"] for frame in results["backends"]["torch"]["frames"]
    ]


def test_bad_checkpoint_or_too_few_keyframes_is_bad_input(run_rsdfm, tmp_path: Path) -> None:
    missing = run_rsdfm("bench", "session", "--checkpoint", tmp_path / "none.pt")
    assert missing.returncode == 3 and b"does not exist" in missing.stderr
    no_export = run_rsdfm("bench", "session", "--backend", "onnx", "--quiet")
    assert no_export.returncode == 2 and b"--onnx DIR" in no_export.stderr
    # The demo's scene has 10 keyframes: 10 timed ones and the warm-up do not fit.
    short = run_rsdfm("bench", "session", "--frames", "10", "--quiet")
    assert short.returncode == 3 and b"has 10 keyframes" in short.stderr


def test_the_clock_gives_each_moment_to_the_innermost_stage(monkeypatch: pytest.MonkeyPatch) -> None:
    ticks = iter([0, 10, 25, 30, 32, 40, 100, 101])
    monkeypatch.setattr(session.time, "perf_counter_ns", lambda: next(ticks))
    clock = StageClock()
    with clock.stage("outer"):  # 0
        with clock.stage("inner"):  # 10
            pass  # 25
        with clock.stage("inner"):  # 30
            pass  # 32
    # 40; nothing is open until 100
    with clock.stage("later"):
        pass  # 101
    spent, entered = clock.take()
    assert spent == {"outer": 10 + 5 + 8, "inner": 15 + 2, "later": 1}
    assert entered == {"outer": 1, "inner": 2, "later": 1}
    assert clock.take() == ({}, {})
