"""`rsdfm simulate` and `rsdfm dataset-stats` on the command line."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from conftest import TINY_DATA


@pytest.mark.parametrize(
    ("args", "message"),
    [
        ((), "--out is required"),
        (("--out", TINY_DATA), "will not overwrite"),
        (("--out", "unused", "--seed", "-1"), "--seed"),
        (("--out", "unused", "--image-size", "12x9"), "outside 16..8192"),
        (("--out", "unused", "--uav-heights", "30,abc"), "heights"),
    ],
)
def test_simulate_usage_errors_are_one_line_with_exit_2(
    run_rsdfm, tmp_path: Path, args, message: str
) -> None:
    result = run_rsdfm("simulate", *args, cwd=tmp_path)
    lines = result.stderr.decode().strip().splitlines()
    assert result.returncode == 2 and len(lines) == 1 and message in lines[0]
    assert not (tmp_path / "unused").exists()


def test_benchmark_times_frames_without_writing(run_rsdfm, tmp_path: Path) -> None:
    result = run_rsdfm("simulate", "--benchmark", "1", "--image-size", "64x36", "--json", "-", cwd=tmp_path)
    assert result.returncode == 0, result.stderr.decode()
    report = json.loads(result.stdout)  # stdout carries the JSON alone; the human line went to stderr
    assert "1 frames of 5 UAVs at 64x36" in result.stderr.decode()
    assert report["image_size"] == [64, 36] and report["uavs"] == 5 and report["frame_wall_s"]["min"] > 0
    assert list(tmp_path.iterdir()) == []


def test_dataset_stats_writes_four_charts_and_their_numbers(run_rsdfm, tmp_path: Path) -> None:
    result = run_rsdfm("dataset-stats", TINY_DATA, "--out", tmp_path)
    assert result.returncode == 0, result.stderr.decode()
    assert len(list(tmp_path.glob("*.png"))) == 4
    stats = json.loads((tmp_path / "dataset_stats.json").read_text())
    per_class = stats["objects_per_class"]["annotations"]
    seen = stats["objects_seen_by_n_uavs"]["counts"]
    assert sum(per_class.values()) == sum(seen) and all(per_class.values())
    assert len(seen) == 6 and sum(seen[2:]) > 0  # objects that several UAVs see
