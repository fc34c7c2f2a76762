"""The conventions every `rsdfm` subcommand shares (rsdfm.commandline, rsdfm.cli)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

import rsdfm
from conftest import SHIPPED_CHECKPOINT, TINY_DATA, WIRE_FIXTURES
from rsdfm.cli import build_parser
from rsdfm.commandline import threads_or_available, write_json


def test_version(run_rsdfm) -> None:
    result = run_rsdfm("--version")
    assert result.returncode == 0 and result.stdout.decode().strip() == f"rsdfm {rsdfm.__version__}"


def test_the_parser_builds_where_the_os_cannot_tell_the_cpu_affinity(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delattr(os, "sched_getaffinity", raising=False)  # macOS, Windows
    build_parser()
    assert threads_or_available(None) == (os.cpu_count() or 1)
    assert threads_or_available(3) == 3


def test_eval_json_to_stdout_carries_the_json_alone(run_rsdfm) -> None:
    args = (
        "eval",
        "--checkpoint",
        SHIPPED_CHECKPOINT,
        "--data",
        TINY_DATA,
        "--max-samples",
        "1",
        "--no-timing",
    )
    result = run_rsdfm(*args, "--json", "-")
    assert result.returncode == 0, result.stderr.decode()
    document = json.loads(result.stdout)  # the table went to stderr
    assert document["split"] == "val" and set(document["methods"]) == {"no_collab", "rsdfm"}
    assert "mAP" in result.stderr.decode()
    quiet = run_rsdfm(*args, "--json", "-", "--quiet")
    assert quiet.stderr == b"" and json.loads(quiet.stdout)["methods"] == document["methods"]


def test_config_overrides_reach_the_run_and_bad_ones_are_usage_errors(run_rsdfm, tmp_path: Path) -> None:
    common = ("train", "--config", "tiny", "--data", TINY_DATA, "--out", tmp_path / "run")
    result = run_rsdfm(*common, "--set", "model.collaboration.hlfdc.windw=8")
    assert result.returncode == 2 and b"model.collaboration.hlfdc.windw" in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1
    result = run_rsdfm(*common, "--set", "train.lr=fast")
    assert result.returncode == 2 and b"train.lr" in result.stderr
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize("mask", [0o022, 0o027, 0o000])
def test_written_files_get_the_mode_a_new_file_gets_under_the_umask(tmp_path: Path, mask: int) -> None:
    """Created with that mode by the system, in a process of that umask (setting the umask here would
    change it for the whole test process)."""
    target = tmp_path / "result.json"
    script = (
        f"import os; os.umask({mask}); from rsdfm.files import write_json; write_json({str(target)!r}, [1])"
    )
    subprocess.run([sys.executable, "-c", script], check=True)
    assert target.stat().st_mode & 0o777 == 0o666 & ~mask and json.loads(target.read_text()) == [1]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["result.json"]  # no temporary left beside it


def test_the_cli_imports_where_there_is_no_fcntl() -> None:
    """Windows has no fcntl: importing the package and building every subcommand must not need it."""
    script = "import sys; sys.modules['fcntl'] = None; from rsdfm.cli import build_parser; build_parser()"
    result = subprocess.run([sys.executable, "-c", script], capture_output=True)
    assert result.returncode == 0, result.stderr.decode()


@pytest.mark.parametrize("command", [("train", "--data", "d", "--out", "o"), ("bench", "step")])
def test_run_config_commands_default_to_the_same_config(command: tuple[str, ...]) -> None:
    assert build_parser().parse_args(command).config == "cpu"


def test_train_without_a_config_trains_the_cpu_one(run_rsdfm, tmp_path: Path) -> None:
    # A window the 100 × 100 cells of cpu's BEV cannot hold (tiny's has 30): the error shows which loaded.
    result = run_rsdfm(
        "train",
        "--data",
        TINY_DATA,
        "--out",
        tmp_path / "run",
        "--set",
        "model.collaboration.hlfdc.window=101",
    )
    assert result.returncode == 2 and b"(100 cells a side)" in result.stderr, result.stderr


def test_a_failed_write_keeps_the_file_that_was_there(tmp_path: Path) -> None:
    target = tmp_path / "result.json"
    target.write_text("precious")
    with pytest.raises(TypeError):
        write_json(target, {"not json": object()})
    assert target.read_text() == "precious" and sorted(p.name for p in tmp_path.iterdir()) == ["result.json"]


def test_a_closed_pipe_is_not_an_error() -> None:
    # The reader goes away before the command writes (as `| head -c1` does once it has its byte).
    process = subprocess.Popen(
        [sys.executable, "-m", "rsdfm.cli", "decode", str(WIRE_FIXTURES / "f32.bin"), "-o", "-"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )
    assert process.stdout is not None and process.stderr is not None
    process.stdout.close()
    stderr = process.stderr.read()
    assert process.wait(timeout=120) == 0 and stderr == b""
