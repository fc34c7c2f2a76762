"""The benchmark's numpy baseline does the crate's work: it produces the very same message bytes."""

from __future__ import annotations

import json

import numpy as np
import pytest

from rsdfm import codec
from rsdfm.bench.codec import CRATE_ROWS, ROWS, bev_features, numpy_encode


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


def test_bench_command_writes_every_required_figure(run_rsdfm, tmp_path) -> None:
    out = tmp_path / "bench.json"
    result = run_rsdfm("bench", "codec", "--repeats", "1", "--threads", "1", "--json", out)
    assert result.returncode == 0, result.stderr.decode()
    results = json.loads(out.read_text())
    required = (
        "warp_speedup_vs_torch",
        "encode_int8_speedup_vs_numpy",
        "encode_int8_vs_memcpy",
        "decode_int8_vs_memcpy",
        "wire_bytes_ratio_int8_zstd",
        "warp_crate_vs_memcpy",
        "warp_torch_vs_memcpy",
    )
    assert all(results[key] > 0 for key in required)
    # Ratios, not timings: the message sizes are exact, and the crate and its baselines agree.
    assert (
        results["wire_bytes_ratio"]["f32"]
        > results["wire_bytes_ratio"]["f16"]
        > results["wire_bytes_ratio"]["int8"]
    )
    assert results["wire_bytes_ratio_int8_zstd"] < results["wire_bytes_ratio"]["int8"]
    assert results["checks"]["numpy_encode_bytes_identical"] is True
    # torch builds its sampling grid in float32 (maps here reach ~3); test_codec_warp pins the crate to a
    # float64 oracle, so this only checks that both sides warp the same way.
    assert results["checks"]["warp_max_abs_diff_vs_torch"] < 1e-3
    assert results["checks"]["warp_plan_reused_identical"] is True
    assert "warp_crate_vs_memcpy" in result.stdout.decode()
    # Every row of issue 13's table, at both sizes, in memcpys of its input, and on one thread.
    legacy = ("warp_crate", "memcpy_warp_input", "memcpy_input", "encode_int8", "decode_int8", "encode_f16")
    assert set(legacy) | {"decode_f16", "encode_int8_zstd"} <= set(results["times_s"])
    for name in ("paper", "cpu"):
        size = results["sizes"][name]
        assert set(size["vs_memcpy"]) == {row.operation for row in ROWS}
        assert all(ratio > 0 for ratio in size["vs_memcpy"].values())
        assert set(results["thread_scaling"]["1"][name]) == {row.operation for row in CRATE_ROWS}
        assert size["wire_bytes"]["int8+zstd"] < size["wire_bytes"]["int8"]
    assert results["sizes"]["cpu"]["workload"]["warp"] == [32, 100, 100]
    assert results["targets"]["SE(2) warp"] == 1.5


def test_bench_command_rejects_bad_arguments(run_rsdfm) -> None:
    result = run_rsdfm("bench", "codec", "--repeats", "0")
    assert result.returncode == 2
    assert result.stderr.decode().count("\n") == 1 and "--repeats" in result.stderr.decode()
