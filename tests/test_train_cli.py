"""`rsdfm train` / `rsdfm eval` end to end on a tiny simulated dataset: checkpoints, exact resume, DDP."""

from __future__ import annotations

import csv
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from conftest import REPO, checkpoint_weights, run_config_file
from rsdfm.cli import main
from rsdfm.models.checkpoint import model_from_checkpoint

#: Bound on the two-process torchrun training (one epoch of the tiny config, on a loaded machine).
TORCHRUN_TIMEOUT_S = 300


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """2 scenes × 3 keyframes at 176×99 (one train scene, one val scene)."""
    root = tmp_path_factory.mktemp("airco") / "data"
    args = ["simulate", "--out", str(root), "--scenes", "2", "--frames", "3", "--seed", "3"]
    assert main([*args, "--image-size", "176x99", "--val-fraction", "0.5", "--quiet"]) == 0
    return root


@pytest.fixture(scope="module")
def straight_run(dataset: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """An uninterrupted 2-epoch run of the tiny config."""
    directory = tmp_path_factory.mktemp("straight")
    out = directory / "run"
    config = run_config_file(directory, "tiny")
    assert main(["train", "--config", str(config), "--data", str(dataset), "--out", str(out)]) == 0
    return out


@pytest.mark.slow
def test_train_writes_a_self_contained_checkpoint_and_eval_reports_both_methods(
    dataset: Path, straight_run: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = straight_run
    rows = (out / "log.csv").read_text().splitlines()
    assert rows[0].startswith("time,epoch,step,lr,loss") and len(rows) >= 3
    model, config, _ = model_from_checkpoint(out / "checkpoints" / "last.pt")
    assert config.model.collaboration.hlfdc.window == 3 and config.train.epochs == 2
    for name, tensor in model.state_dict().items():
        torch.testing.assert_close(tensor, checkpoint_weights(out / "checkpoints" / "last.pt")[name])
    best = torch.load(out / "checkpoints" / "best.pt", weights_only=True)  # its eval JSON is plain data
    assert set(best["val"]["methods"]) == {"no_collab", "rsdfm"}

    report = tmp_path / "eval.json"
    checkpoint = str(out / "checkpoints" / "last.pt")
    args = [
        "eval",
        "--checkpoint",
        checkpoint,
        "--data",
        str(dataset),
        "--json",
        str(report),
        "--max-samples",
        "2",
    ]
    assert main(args) == 0
    result = json.loads(report.read_text())
    for method in ("no_collab", "rsdfm"):
        for scope in ("long", "short"):
            assert set(result["methods"][method][scope]) >= {
                "mAP",
                "mATE",
                "mASE",
                "mAOE",
                "excluded_classes",
            }
    assert result["transmission_ratio"] == pytest.approx(0.5 + 0.5 / 9)  # tiny: M = 3
    assert result["inference"]["uavs"] == 5
    assert "rsdfm" in capsys.readouterr().out


@pytest.mark.slow
def test_checkpoints_between_epochs_change_nothing(dataset: Path, straight_run: Path, tmp_path: Path) -> None:
    out = tmp_path / "often"
    config = run_config_file(tmp_path, "tiny", checkpoint_every_steps=1)
    assert main(["train", "--config", str(config), "--data", str(dataset), "--out", str(out)]) == 0
    a, b = (
        checkpoint_weights(straight_run / "checkpoints" / "last.pt"),
        checkpoint_weights(out / "checkpoints" / "last.pt"),
    )
    for name in a:
        torch.testing.assert_close(a[name], b[name], rtol=0, atol=0, msg=name)


@pytest.mark.slow
def test_resume_continues_bit_for_bit(dataset: Path, straight_run: Path, tmp_path: Path) -> None:
    resumed = tmp_path / "resumed"
    config = run_config_file(tmp_path, "tiny")
    # A budget that runs out after the first step stops mid-epoch; resuming with the full config must land on
    # exactly the weights of the uninterrupted run (same order, RNG, optimizer state and schedule).
    cut = run_config_file(tmp_path, "tiny", "cut", time_budget_minutes="1.0e-9")
    assert main(["train", "--config", str(cut), "--data", str(dataset), "--out", str(resumed)]) == 0
    assert torch.load(resumed / "checkpoints" / "last.pt", weights_only=True)["step"] == 1
    # A row past the checkpoint, as a run killed before its next checkpoint leaves: the resume drops it.
    log = resumed / "log.csv"
    header = log.read_text().splitlines()[0].split(",")
    killed = {"time": "9.9", "epoch": "1", "step": "2", "loss": "999.0"}
    log.write_text(log.read_text() + ",".join(killed.get(name, "") for name in header) + "\r\n")
    assert (
        main(["train", "--config", str(config), "--data", str(dataset), "--out", str(resumed), "--resume"])
        == 0
    )
    a, b = (
        checkpoint_weights(straight_run / "checkpoints" / "last.pt"),
        checkpoint_weights(resumed / "checkpoints" / "last.pt"),
    )
    assert a.keys() == b.keys()
    for name in a:
        torch.testing.assert_close(a[name], b[name], rtol=0, atol=0, msg=name)
    with log.open(newline="") as f:
        rows = list(csv.DictReader(f))
    assert "999.0" not in {row["loss"] for row in rows}
    assert [int(row["step"]) for row in rows] == sorted(int(row["step"]) for row in rows)


@pytest.mark.slow
@pytest.mark.timeout(TORCHRUN_TIMEOUT_S + 60)  # torchrun's own bound below fails first, with its stderr
def test_runs_unchanged_under_torchrun_with_two_processes(dataset: Path, tmp_path: Path) -> None:
    out = tmp_path / "ddp"
    env = {
        **os.environ,
        "PYTHONPATH": os.pathsep.join([str(REPO / "python"), os.environ.get("PYTHONPATH", "")]),
    }
    # --standalone: torchrun's rendezvous store listens on localhost:0 and the workers' store is the agent's
    # own TCPStore, also opened on port 0, so every port is the one the OS gave a socket that stays bound
    # (no pick-then-bind race with other runs). Only with store sharing disabled would torchrun pick a free
    # port and let it go before the workers bind it, hence the variable is dropped.
    env.pop("TORCH_DISABLE_SHARE_RDZV_TCP_STORE", None)
    command = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2"]
    command += ["-m", "rsdfm.cli", "train", "--config", str(run_config_file(tmp_path, "tiny", epochs=1))]
    command += ["--data", str(dataset), "--out", str(out)]
    done = subprocess.run(
        command, env=env, capture_output=True, text=True, timeout=TORCHRUN_TIMEOUT_S, check=False
    )
    assert done.returncode == 0, done.stderr[-2000:]
    checkpoint = torch.load(out / "checkpoints" / "last.pt", weights_only=True)
    assert len(checkpoint["rng"]) == 2  # one RNG state per rank, for an exact resume
    # 3 training samples over 2 ranks: the sampler pads to 4, 2 steps per rank.
    assert checkpoint["step"] == 2


def test_user_mistakes_are_one_line_errors(
    dataset: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    config = str(run_config_file(tmp_path, "tiny", epochs=1))
    assert main(["eval", "--checkpoint", str(tmp_path / "missing.pt"), "--data", str(dataset)]) == 3
    assert (
        main(["train", "--config", config, "--data", str(tmp_path / "nowhere"), "--out", str(tmp_path / "r")])
        == 3
    )
    assert (
        main(["train", "--config", config, "--data", str(dataset), "--out", str(tmp_path / "r"), "--resume"])
        == 3
    )
    (tmp_path / "not-a-checkpoint.pt").write_bytes(b"hello")
    assert main(["eval", "--checkpoint", str(tmp_path / "not-a-checkpoint.pt"), "--data", str(dataset)]) == 3
    assert (
        main(["train", "--config", "no-such-config", "--data", str(dataset), "--out", str(tmp_path / "r")])
        == 2
    )
    errors = [line for line in capsys.readouterr().err.splitlines() if line]
    assert len(errors) == 5 and all(line.startswith("rsdfm ") and "error" in line for line in errors)


@pytest.mark.slow
def test_export_keeps_only_what_inference_needs(straight_run: Path, tmp_path: Path) -> None:
    source, target = straight_run / "checkpoints" / "last.pt", tmp_path / "small.pt"
    assert (
        main(["export", str(source), "-o", str(target), "--half", "--data-command", "rsdfm simulate ..."])
        == 0
    )
    exported = torch.load(target, weights_only=True)
    assert "optimizer" not in exported and exported["provenance"]["data_command"] == "rsdfm simulate ..."
    assert target.stat().st_size < source.stat().st_size / 2
    model, config, _ = model_from_checkpoint(target)
    assert config.name == "run"
    for name, tensor in checkpoint_weights(source).items():
        torch.testing.assert_close(model.state_dict()[name], tensor.half().to(tensor.dtype), rtol=0, atol=0)
