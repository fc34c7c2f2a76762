"""`rsdfm bench codec`: its numpy baseline produces the crate's very bytes, and its results say what they
measured (workloads, exact message sizes, ratios of the times reported), at a small size and, in the slow
tier, at the paper's."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml

from conftest import REPO, SMALL_GRID, message_size
from rsdfm import codec
from rsdfm.bench import codec as bench_codec
from rsdfm.bench.codec import bev_features, numpy_encode


@pytest.mark.parametrize("quant", codec.QUANTS)
def test_numpy_baseline_writes_the_crates_bytes(bev_tensors, message_header, quant: str) -> None:
    high = bev_tensors["high"]
    high[0] = 0.0  # all-zero channel
    high[1] = -np.abs(high[1])  # non-positive channel
    high[2, :, :8] = np.round(high[2, :, :8] * 4) / 4  # values on exact quarter steps (rounding ties)
    expected = codec.encode(bev_tensors, message_header, quant=quant)
    assert numpy_encode(bev_tensors, message_header, quant=quant) == expected


def test_numpy_baseline_on_bev_like_maps(rng, message_header) -> None:
    # ~200 k values: enough that a change in the codes' rounding arithmetic (f32 vs f64, ties) shows up.
    tensors = {"high": bev_features(rng, 16, 96, 128), "low": bev_features(rng, 16, 24, 32)}
    assert (tensors["high"] == 0).mean() > 0.2
    grid = (-48.0, 48.0, -36.0, 36.0, 0.75)
    header = message_header.replace(grid=grid)
    expected = codec.encode(tensors, header, quant="int8")
    assert numpy_encode(tensors, header, quant="int8") == expected


#: A row of issue 13's table that has a target, by name (docs/performance.md reads them by these names).
TARGETED_ROWS = {
    "SE(2) warp",
    "int8 encode high+low",
    "int8 decode",
    "f16 encode",
    "f16 decode",
    "int8 + zstd encode",
}


def message_shapes(channels: int, rows: int, cols: int, window: int) -> dict[str, tuple[int, ...]]:
    """The bench's message: ``high`` [C/2, Y, X] and ``low`` [C/2, Y/M, X/M]."""
    half = channels // 2
    return {"high": (half, rows, cols), "low": (half, rows // window, cols // window)}


def assert_size_results(size: dict, grid: tuple[float, ...], channels: int, rows: int, cols: int) -> None:
    """One size's section of the results: the workload of that grid, its messages' exact sizes, and every
    ratio that of the times it reports."""
    window = 4
    shapes = message_shapes(channels, rows, cols, window)
    assert size["workload"] == {
        "message": {name: list(shape) for name, shape in shapes.items()},
        "warp": [channels, rows, cols],
        "grid": list(grid),
    }
    full_bev = channels * rows * cols * 4
    assert size["full_bev_fp32_bytes"] == full_bev
    for quant in ("f32", "f16", "int8"):
        assert size["wire_bytes"][quant] == message_size(shapes, grid, window, quant), quant
    # The features are half zeros: zstd must gain on them at either level.
    assert max(size["wire_bytes"]["int8+zstd"], size["wire_bytes"]["int8+zstd1"]) < size["wire_bytes"]["int8"]
    for quant, ratio in size["wire_bytes_ratio"].items():
        assert ratio == pytest.approx(size["wire_bytes"][quant] / full_bev), quant
    times = size["times_s"]
    assert all(0 < size["fastest_times_s"][name] <= time for name, time in times.items())
    ratios = size["vs_memcpy"]
    assert set(ratios) >= TARGETED_ROWS
    assert ratios["SE(2) warp"] == pytest.approx(times["warp_crate"] / times["memcpy_warp_input"])
    assert ratios["int8 encode high+low"] == pytest.approx(times["encode_int8"] / times["memcpy_input"])
    assert ratios["numpy int8 encode"] == pytest.approx(times["encode_int8_numpy"] / times["memcpy_input"])
    checks = size["checks"]
    assert checks["numpy_encode_bytes_identical"] is True and checks["warp_plan_reused_identical"] is True
    # torch builds its sampling grid in float32; test_codec_warp pins the crate to a float64 oracle.
    assert checks["warp_max_abs_diff_vs_torch"] < 1e-3


def test_bench_measures_every_workload_of_a_size(monkeypatch: pytest.MonkeyPatch) -> None:
    """`measure` at one small size (X ≠ Y, C = 8), in this process: the schema of a size's results."""
    monkeypatch.setattr(bench_codec, "SIZES", (bench_codec.Size("small", SMALL_GRID, 8, 4),))
    monkeypatch.setenv("RAYON_NUM_THREADS", "1")  # measure() sets it; monkeypatch puts it back after
    torch_threads = torch.get_num_threads()
    try:
        results = bench_codec.measure(repeats=2, threads=1, progress=False)
    finally:
        torch.set_num_threads(torch_threads)
    assert set(results["sizes"]) == {"small"}
    assert_size_results(results["sizes"]["small"], SMALL_GRID, channels=8, rows=24, cols=32)
    assert results["threads"] == {"torch": 1, "rayon": 1, "numpy": 1}
    demo = yaml.safe_load((REPO / "python" / "rsdfm" / "configs" / "sessions" / "demo.yaml").read_text())
    assert results["zstd_level"] == demo["session"]["zstd_level"]


@pytest.mark.slow  # the paper's sizes: a 64 × 200 × 200 warp and a 32 × 200 × 200 message, in a fresh process
def test_bench_command_writes_both_sizes_and_the_thread_scaling(run_rsdfm, tmp_path: Path) -> None:
    out = tmp_path / "bench.json"
    result = run_rsdfm("bench", "codec", "--repeats", "1", "--threads", "1", "--json", out)
    assert result.returncode == 0, result.stderr.decode()
    results = json.loads(out.read_text())
    assert set(results["sizes"]) == {"paper", "cpu"}
    paper = (-75.0, 75.0, -75.0, 75.0, 0.75)
    assert_size_results(results["sizes"]["paper"], paper, channels=64, rows=200, cols=200)
    assert_size_results(results["sizes"]["cpu"], (*paper[:4], 1.5), channels=32, rows=100, cols=100)
    # The headline figures are the paper size's; one thread count was asked for: its scaling is this run.
    paper_results = results["sizes"]["paper"]
    times = paper_results["times_s"]
    assert results["times_s"] == times and results["wire_bytes"] == paper_results["wire_bytes"]
    speedup = times["warp_torch_grid_sample"] / times["warp_crate"]
    assert results["warp_speedup_vs_torch"] == pytest.approx(speedup)
    assert set(results["targets"]) == TARGETED_ROWS and results["repeats"] == 1
    assert set(results["thread_scaling"]) == {"1"}
    scaling = results["thread_scaling"]["1"]["paper"]
    assert set(scaling) >= TARGETED_ROWS
    assert all(ratio == paper_results["vs_memcpy"][row] for row, ratio in scaling.items())
    table = result.stdout.decode()
    assert "paper sizes: message" in table and "cpu sizes: message" in table and "thread scaling" in table


def test_bench_command_rejects_bad_arguments(run_rsdfm) -> None:
    result = run_rsdfm("bench", "codec", "--repeats", "0")
    assert result.returncode == 2
    assert result.stderr.decode().count("\n") == 1 and "--repeats" in result.stderr.decode()
