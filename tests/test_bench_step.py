"""`rsdfm bench step`: every variant timed on the same steps, the first the baseline, and bad input."""

from __future__ import annotations

import json
from pathlib import Path

from conftest import TINY_DATA


def test_the_variants_are_timed_side_by_side_against_the_first(run_rsdfm, tmp_path: Path) -> None:
    out = tmp_path / "step.json"
    args = ("bench", "step", "--config", "tiny-tasks", "--data", TINY_DATA, "--steps", 2, "--rounds", 1)
    result = run_rsdfm(*args, "--json", out)
    assert result.returncode == 0, result.stderr
    results = json.loads(out.read_text())
    assert list(results["seconds_per_step"]) == ["fp32", "bf16"]
    assert all(len(times) == 2 for times in results["times_s"].values())  # the warm-up round not counted
    assert results["speedup"]["fp32"] == 1.0
    bf16 = results["seconds_per_step"]["fp32"] / results["seconds_per_step"]["bf16"]
    assert results["speedup"]["bf16"] == bf16
    assert "bf16" in result.stdout.decode() and "vs fp32" in result.stdout.decode()


def test_a_missing_dataset_is_a_one_line_error(run_rsdfm, tmp_path: Path) -> None:
    result = run_rsdfm("bench", "step", "--config", "tiny", "--data", tmp_path)
    assert result.returncode != 0 and "is not an rsdfm dataset" in result.stderr.decode()
