"""`rsdfm bench codec`: the crate against plain baselines, measured side by side in one run.

Workloads are the paper's sizes (C = 64 on the 200 × 200 long-range grid):
- the message ``high`` [32, 200, 200] + ``low`` [32, 50, 50] (HLFDC window M = 4), int8 / f16 / f32;
- the SE(2) warp of a [64, 200, 200] map between two UAVs.

Baselines: torch ``affine_grid`` + ``grid_sample`` on the matching normalised matrix (the warp's test
oracle); :func:`numpy_encode`, a plain numpy implementation of the same quantise + pack that produces the
very same bytes; and a memcpy (``np.copyto``) of the message's float32 input. Every figure is the median of
``repeats`` timed rounds (each round runs every workload once) after one warm-up; torch and the crate's
rayon pool use the same number of threads.
"""

from __future__ import annotations

import os
import platform
import statistics
import struct
import time
import zlib
from collections.abc import Callable, Mapping
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from rsdfm.codec import Header

# Paper-size workload (DESIGN.md §4): long range [-75, 75]² m at 0.75 m, C = 64, HLFDC window M = 4.
PAPER_GRID = (-75.0, 75.0, -75.0, 75.0, 0.75)
CHANNELS = 64
WINDOW = 4
ZSTD_LEVEL = 3
# Two UAVs 40 m apart with different headings: most receiver cells sample inside the sender's map.
SRC_POSE = (12.0, -25.0, 0.6)
DST_POSE = (-20.0, 5.0, -0.3)
TARGETS = {"warp_speedup_vs_torch": 5.0, "encode_int8_speedup_vs_numpy": 3.0, "encode_int8_vs_memcpy": 3.0}

# Wire format v1 (docs/wire-format.md): the fixed 124-byte header, then the tensor table entries.
_HEADER = struct.Struct("<4sHHIQQ3dd5dIHHQQ")
_DTYPE_CODES = {"f32": 0, "f16": 1, "int8": 2}


# --- the numpy baseline ---------------------------------------------------------------------------


def _round_half_away(values: np.ndarray) -> np.ndarray:
    """Round to nearest, ties away from zero (Rust's ``f64::round``; numpy's rounds ties to even)."""
    rounded = np.round(values)
    ties = np.abs(values - np.trunc(values)) == 0.5
    return np.where(ties, np.trunc(values) + np.sign(values), rounded)


def numpy_quantise_int8(values: np.ndarray) -> bytes:
    """The int8 encoding of ``[C, ...]`` float32: C f32 scales, C i8 zero points, then the i8 codes.

    Per channel, with lo = min(min x, 0) and hi = max(max x, 0): scale = (hi − lo) / 255 rounded up to
    the next float32 (1 for an all-zero channel), zero_point = −128 − round(lo / scale) (float64, ties
    away from zero), q = clamp(round_half_even(x · (1 / scale) + zero_point), −128, 127) in float32, each
    step rounded as the crate rounds it (bit-exact codes).
    """
    flat = values.reshape(values.shape[0], -1)
    lo = np.minimum(flat.min(axis=1), 0).astype(np.float64)
    hi = np.maximum(flat.max(axis=1), 0).astype(np.float64)
    span = hi - lo
    scale = (span / 255).astype(np.float32)
    short = scale.astype(np.float64) * 255 < span
    scale[short] = np.nextafter(scale[short], np.float32(np.inf))
    empty = span == 0
    scale[empty] = 1
    zero_point = np.where(empty, -128.0, -128.0 - _round_half_away(lo / scale.astype(np.float64)))
    inv_scale = np.float32(1) / scale
    # (x · inv_scale) + (zero_point + 512), each rounded to float32; the codes sit in [384, 639] + 512.
    shifted = flat * inv_scale[:, None]
    shifted += (zero_point + 512).astype(np.float32)[:, None]
    codes = (np.rint(np.clip(shifted, 384, 639, out=shifted)) - 512).astype(np.int8)
    return scale.astype("<f4").tobytes() + zero_point.astype(np.int8).tobytes() + codes.tobytes()


def numpy_encode(tensors: Mapping[str, np.ndarray], header: Header, quant: str = "f32") -> bytes:
    """A whole uncompressed message (wire format v1) from numpy and ``struct``: the crate's bytes exactly.

    Only ``header``'s field values are taken from the crate; the packing is this function's own.
    """
    table, payload = [], []
    for name, array in tensors.items():
        values = np.ascontiguousarray(array, dtype=np.float32)
        if not np.isfinite(values).all():
            raise ValueError(f"tensor {name!r} has non-finite values")
        if quant == "f32":
            data = values.astype("<f4").tobytes()
        elif quant == "f16":
            data = values.astype("<f2").tobytes()
        else:
            data = numpy_quantise_int8(values)
        encoded_name = name.encode()
        table.append(
            struct.pack(
                f"<B{len(encoded_name)}sBB", len(encoded_name), encoded_name, _DTYPE_CODES[quant], values.ndim
            )
            + struct.pack(f"<{values.ndim}IQ", *values.shape, len(data))
        )
        payload.append(data)
    payload_len = sum(map(len, payload))
    fixed = _HEADER.pack(
        b"RSDF",
        1,
        0,
        header.sender,
        header.seq,
        header.stamp_ns,
        *header.pose,
        header.altitude,
        *header.grid,
        header.window,
        len(table),
        0,
        payload_len,
        payload_len,
    )
    body = b"".join([fixed, *table, *payload])
    return body + struct.pack("<I", zlib.crc32(body))


# --- measurement ----------------------------------------------------------------------------------


def median_times(
    workloads: Mapping[str, Callable[[], Any]], repeats: int, progress: bool = True
) -> dict[str, float]:
    """Median wall time of each workload over ``repeats`` rounds, after one untimed warm-up each.

    Every round runs every workload once, so a change in machine load (the host may be shared) hits the
    crate and its baselines alike instead of skewing their ratio.
    """
    from tqdm import tqdm

    for fn in workloads.values():
        fn()
    samples: dict[str, list[float]] = {name: [] for name in workloads}
    for _ in tqdm(range(repeats), desc="bench codec", unit="round", disable=not progress):
        for name, fn in workloads.items():
            start = time.perf_counter()
            fn()
            samples[name].append(time.perf_counter() - start)
    return {name: statistics.median(times) for name, times in samples.items()}


def bev_features(rng: np.random.Generator, channels: int, rows: int, cols: int) -> np.ndarray:
    """BEV-like float32 maps [C, Y, X]: ReLU of spatially smoothed noise (about half the cells are 0)."""
    noise = rng.standard_normal((channels, rows + 8, cols + 8))
    # A 9 × 9 box blur by cumulative sums gives structure over ~7 m, as a feature map has.
    summed = noise.cumsum(axis=1).cumsum(axis=2)
    summed = np.pad(summed, ((0, 0), (1, 0), (1, 0)))
    blurred = (summed[:, 9:, 9:] - summed[:, :-9, 9:] - summed[:, 9:, :-9] + summed[:, :-9, :-9]) / 9.0
    return np.maximum(blurred + 0.1 * rng.standard_normal(blurred.shape), 0).astype(np.float32)


def run(repeats: int, threads: int, progress: bool = True) -> dict[str, Any]:
    """Measure every workload; returns the JSON-ready results (ratios, raw times, checks)."""
    # The crate's rayon pool is created on its first parallel call and reads this variable then.
    os.environ["RAYON_NUM_THREADS"] = str(threads)
    import torch
    import torch.nn.functional as F

    from rsdfm import codec
    from rsdfm.codec.torch_ops import grid_sample_theta

    torch.set_num_threads(threads)
    load_before = os.getloadavg()[0]
    rng = np.random.default_rng(0)
    rows, cols = codec.grid_shape(PAPER_GRID)
    half = CHANNELS // 2
    tensors = {
        "high": bev_features(rng, half, rows, cols),
        "low": bev_features(rng, half, rows // WINDOW, cols // WINDOW),
    }
    header = codec.Header(
        sender=1, seq=7, stamp_ns=1_000_000_000, pose=SRC_POSE, altitude=60.0, grid=PAPER_GRID, window=WINDOW
    )
    warp_input = bev_features(rng, CHANNELS, rows, cols)
    warp_torch_input = torch.from_numpy(warp_input)[None]
    theta = torch.from_numpy(grid_sample_theta(SRC_POSE, DST_POSE, PAPER_GRID)).float()[None]
    copies = {name: np.empty_like(array) for name, array in tensors.items()}
    warp_copy = np.empty_like(warp_input)
    messages = {quant: codec.encode(tensors, header, quant=quant) for quant in ("f32", "f16", "int8")}
    messages["int8+zstd"] = codec.encode(tensors, header, quant="int8", zstd_level=ZSTD_LEVEL)

    def torch_warp() -> torch.Tensor:
        with torch.no_grad():
            sampling = F.affine_grid(theta, list(warp_torch_input.shape), align_corners=False)
            return F.grid_sample(warp_torch_input, sampling, padding_mode="zeros", align_corners=False)

    def memcpy() -> None:
        for name, array in tensors.items():
            np.copyto(copies[name], array)

    workloads: dict[str, Callable[[], Any]] = {
        "warp_crate": lambda: codec.warp(warp_input, SRC_POSE, DST_POSE, PAPER_GRID),
        "warp_torch_grid_sample": torch_warp,
        # The floor of any out-of-place warp: read the map once, write the output once.
        "memcpy_warp_input": lambda: np.copyto(warp_copy, warp_input),
        "memcpy_input": memcpy,
        "encode_int8_numpy": lambda: numpy_encode(tensors, header, quant="int8"),
    }
    for quant in ("int8", "f16", "f32"):
        workloads[f"encode_{quant}"] = lambda q=quant: codec.encode(tensors, header, quant=q)
        workloads[f"decode_{quant}"] = lambda q=quant: codec.decode(messages[q]).tensors
    workloads["encode_int8_zstd"] = lambda: codec.encode(tensors, header, quant="int8", zstd_level=ZSTD_LEVEL)
    workloads["decode_int8_zstd"] = lambda: codec.decode(messages["int8+zstd"]).tensors

    times = median_times(workloads, repeats, progress)
    load_after = os.getloadavg()[0]

    full_bev_bytes = CHANNELS * rows * cols * 4
    warp_error = float(np.abs(workloads["warp_crate"]() - torch_warp()[0].numpy()).max())
    results: dict[str, Any] = {
        "warp_speedup_vs_torch": times["warp_torch_grid_sample"] / times["warp_crate"],
        "encode_int8_speedup_vs_numpy": times["encode_int8_numpy"] / times["encode_int8"],
        "encode_int8_vs_memcpy": times["encode_int8"] / times["memcpy_input"],
        "decode_int8_vs_memcpy": times["decode_int8"] / times["memcpy_input"],
        "wire_bytes_ratio_int8_zstd": len(messages["int8+zstd"]) / full_bev_bytes,
        "warp_crate_vs_memcpy": times["warp_crate"] / times["memcpy_warp_input"],
        "warp_torch_vs_memcpy": times["warp_torch_grid_sample"] / times["memcpy_warp_input"],
        "wire_bytes_ratio": {quant: len(data) / full_bev_bytes for quant, data in messages.items()},
        "wire_bytes": {quant: len(data) for quant, data in messages.items()},
        "full_bev_fp32_bytes": full_bev_bytes,
        "times_s": times,
        "targets": TARGETS,
        "checks": {
            "numpy_encode_bytes_identical": numpy_encode(tensors, header, quant="int8") == messages["int8"],
            "warp_max_abs_diff_vs_torch": warp_error,
        },
        "workload": {
            "message": {name: list(array.shape) for name, array in tensors.items()},
            "warp": list(warp_input.shape),
            "grid": list(PAPER_GRID),
            "zstd_level": ZSTD_LEVEL,
            "features": "ReLU of 9x9 box-blurred Gaussian noise (synthetic; zstd gains on real maps differ)",
        },
        "threads": {
            "torch": torch.get_num_threads(),
            "rayon": threads,
            "numpy": 1,
            "set_by": "torch.set_num_threads and RAYON_NUM_THREADS",
        },
        "repeats": repeats,
        "machine": {
            "cpu": platform.processor() or platform.machine(),
            "cpus_available": len(os.sched_getaffinity(0)),
            "load_average_1min": [load_before, load_after],
        },
        "versions": {
            "torch": torch.__version__,
            "numpy": np.__version__,
            "python": platform.python_version(),
        },
    }
    return results


def format_table(results: Mapping[str, Any]) -> str:
    """The human-readable table of one run."""
    times = results["times_s"]
    ms = {name: 1e3 * seconds for name, seconds in times.items()}
    rows = [
        ("warp 64×200×200 (crate)", ms["warp_crate"], "torch grid_sample", ms["warp_torch_grid_sample"]),
        ("warp 64×200×200 (crate)", ms["warp_crate"], "memcpy of the map", ms["memcpy_warp_input"]),
        ("torch grid_sample", ms["warp_torch_grid_sample"], "memcpy of the map", ms["memcpy_warp_input"]),
        ("encode int8 (crate)", ms["encode_int8"], "numpy quantise+pack", ms["encode_int8_numpy"]),
    ]
    for quant in ("int8", "f16", "f32"):
        rows.append(
            (f"encode {quant} (crate)", ms[f"encode_{quant}"], "memcpy of the input", ms["memcpy_input"])
        )
        rows.append(
            (f"decode {quant} (crate)", ms[f"decode_{quant}"], "memcpy of the input", ms["memcpy_input"])
        )
    rows.append(
        (
            f"encode int8+zstd{ZSTD_LEVEL} (crate)",
            ms["encode_int8_zstd"],
            "memcpy of the input",
            ms["memcpy_input"],
        )
    )
    rows.append(
        (
            f"decode int8+zstd{ZSTD_LEVEL} (crate)",
            ms["decode_int8_zstd"],
            "memcpy of the input",
            ms["memcpy_input"],
        )
    )
    lines = [
        f"{'operation':<28} {'ms':>8}   {'baseline':<22} {'ms':>8}   {'time / baseline':>15}",
        "-" * 90,
    ]
    for name, value, baseline, baseline_ms in rows:
        lines.append(
            f"{name:<28} {value:>8.3f}   {baseline:<22} {baseline_ms:>8.3f}   {value / baseline_ms:>15.3f}"
        )
    lines.append("")
    for key, target in TARGETS.items():
        value = results[key]
        ok = value <= target if key.endswith("vs_memcpy") else value >= target
        bound = "≤" if key.endswith("vs_memcpy") else "≥"
        lines.append(f"{key:<32} {value:8.2f}   (target {bound} {target:g}: {'met' if ok else 'MISSED'})")
    lines.append(f"{'decode_int8_vs_memcpy':<32} {results['decode_int8_vs_memcpy']:8.2f}")
    warp_floor = results["warp_torch_vs_memcpy"] / TARGETS["warp_speedup_vs_torch"]
    lines.append(
        f"{'warp_crate_vs_memcpy':<32} {results['warp_crate_vs_memcpy']:8.2f}   "
        f"(the warp target needs ≤ {warp_floor:.2f}: torch's time / {TARGETS['warp_speedup_vs_torch']:g}, "
        "in copies of the map)"
    )
    for quant, ratio in results["wire_bytes_ratio"].items():
        lines.append(
            f"wire bytes / fp32 full BEV, {quant:<10} {ratio:8.4f}  ({results['wire_bytes'][quant]} bytes)"
        )
    checks = results["checks"]
    threads = results["threads"]
    lines.append(
        f"checks: numpy bytes identical to the crate's: {checks['numpy_encode_bytes_identical']}; "
        f"warp max |crate − torch| = {checks['warp_max_abs_diff_vs_torch']:.2e}"
    )
    lines.append(
        f"threads: torch {threads['torch']}, rayon {threads['rayon']}, numpy 1; "
        f"median of {results['repeats']} rounds; 1-min load average "
        f"{results['machine']['load_average_1min'][0]:.2f} → {results['machine']['load_average_1min'][1]:.2f}"
    )
    return "\n".join(lines)
