"""`rsdfm bench codec`: the crate against a memcpy of the same data and plain baselines, side by side.

Workloads, at the paper's sizes (C = 64 on the 200 × 200 long-range grid) and the ``cpu`` config's
(C = 32 on 100 × 100):
- the message ``high`` [C/2, Y, X] + ``low`` [C/2, Y/4, X/4] (HLFDC window M = 4), int8 / f16 / f32 and
  int8 + zstd at the demo session's level (read from its config) and at level 1;
- the SE(2) warp of a [C, Y, X] map between two UAVs.

Each operation is reported in memcpys (``np.copyto``, one thread) of its own float32 input, the measure
that does not move with the machine (issue 13's table); torch ``affine_grid`` + ``grid_sample`` on the
matching normalised matrix (the warp's test oracle) and :func:`numpy_encode`, a plain numpy quantise +
pack that produces the very same bytes, are rows too. Every figure is the median of ``repeats`` timed
rounds (each round runs every workload of both sizes once) after one warm-up; torch and the crate's
rayon pool use the same number of threads, and the crate's rows are also measured on one thread.
"""

from __future__ import annotations

import multiprocessing
import os
import platform
import statistics
import struct
import time
import zlib
from collections.abc import Callable, Mapping
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from functools import partial
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from rsdfm.codec import Header

# Paper-size workload (docs/design.md §4): long range [-75, 75]² m at 0.75 m, C = 64, HLFDC window M = 4.
PAPER_GRID = (-75.0, 75.0, -75.0, 75.0, 0.75)
# The `cpu` config's grid: the same range at 1.5 m (100 × 100).
CPU_GRID = (-75.0, 75.0, -75.0, 75.0, 1.5)
CHANNELS = 64
WINDOW = 4
# The zstd level the demo session sends with is read from its config; level 1 is timed next to it.
FAST_ZSTD_LEVEL = 1
# Two UAVs 40 m apart with different headings: most receiver cells sample inside the sender's map.
SRC_POSE = (12.0, -25.0, 0.6)
DST_POSE = (-20.0, 5.0, -0.3)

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


@dataclass(frozen=True)
class Size:
    """One size of the workload: the message ``high`` [C/2, Y, X] + ``low`` [C/2, Y/M, X/M] and the
    warp of a [C, Y, X] map, on ``grid``."""

    name: str
    grid: tuple[float, float, float, float, float]
    channels: int
    window: int


#: The paper's sizes (long range at 0.75 m, C = 64) and the ``cpu`` config's (1.5 m, C = 32).
SIZES = (Size("paper", PAPER_GRID, CHANNELS, WINDOW), Size("cpu", CPU_GRID, 32, WINDOW))


@dataclass(frozen=True)
class Row:
    """A row of issue 13's table: ``operation`` timed as ``workload`` over ``baseline`` (a memcpy of the
    operation's float32 input), with the ratio it should reach, if it has one; ``crate`` is false for the
    torch and numpy baselines."""

    operation: str
    workload: str
    baseline: str
    target: float | None = None
    crate: bool = True


#: Every operation against a memcpy of its own input; targets from issue 13 (memcpys, paper sizes).
ROWS = (
    Row("SE(2) warp", "warp_crate", "memcpy_warp_input", 1.5),
    # The warp's two halves, for reading its figure: the plan of a pose pair, then its application to a
    # map into a reused buffer (what a plan serving several maps, or a backward pass, costs per map).
    Row("SE(2) warp plan", "warp_plan_crate", "memcpy_warp_input"),
    Row("SE(2) warp, plan reused", "warp_crate_planned", "memcpy_warp_input"),
    Row("int8 encode high+low", "encode_int8", "memcpy_input", 1.0),
    Row("int8 decode", "decode_int8", "memcpy_input", 0.75),
    Row("f16 encode", "encode_f16", "memcpy_input", 1.5),
    Row("f16 decode", "decode_f16", "memcpy_input", 1.5),
    Row("int8 + zstd encode", "encode_int8_zstd", "memcpy_input", 5.0),
    Row(f"int8 + zstd {FAST_ZSTD_LEVEL} encode", "encode_int8_zstd1", "memcpy_input"),
    Row("f32 encode", "encode_f32", "memcpy_input"),
    Row("f32 decode", "decode_f32", "memcpy_input"),
    Row("int8 + zstd decode", "decode_int8_zstd", "memcpy_input"),
    Row("torch grid_sample warp", "warp_torch_grid_sample", "memcpy_warp_input", crate=False),
    Row("numpy int8 encode", "encode_int8_numpy", "memcpy_input", crate=False),
    # One pass of numpy arithmetic over the map into a reused buffer: a plain read-compute-write next to
    # the copy, for reading the warp's figure.
    Row("numpy 2·x into a buffer", "stream_warp_input", "memcpy_warp_input", crate=False),
)
#: The rows of crate operations, whose thread scaling is reported.
CRATE_ROWS = tuple(row for row in ROWS if row.crate)


def round_times(
    workloads: Mapping[str, Callable[[], Any]], repeats: int, progress: bool = True
) -> dict[str, list[float]]:
    """Wall times of each workload over ``repeats`` rounds, after one untimed warm-up each.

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
    return samples


def bev_features(rng: np.random.Generator, channels: int, rows: int, cols: int) -> np.ndarray:
    """BEV-like float32 maps [C, Y, X]: ReLU of spatially smoothed noise (about half the cells are 0)."""
    noise = rng.standard_normal((channels, rows + 8, cols + 8))
    # A 9 × 9 box blur by cumulative sums gives structure over ~7 m, as a feature map has.
    summed = noise.cumsum(axis=1).cumsum(axis=2)
    summed = np.pad(summed, ((0, 0), (1, 0), (1, 0)))
    blurred = (summed[:, 9:, 9:] - summed[:, :-9, 9:] - summed[:, 9:, :-9] + summed[:, :-9, :-9]) / 9.0
    return np.maximum(blurred + 0.1 * rng.standard_normal(blurred.shape), 0).astype(np.float32)


@dataclass
class SizeWorkloads:
    """The timed operations of one size, the messages they decode and what the checks compare."""

    size: Size
    functions: dict[str, Callable[[], Any]]
    messages: dict[str, bytes]
    tensors: dict[str, np.ndarray]
    header: Header
    warp_input: np.ndarray


def demo_zstd_level() -> int:
    """The zstd level of the ``rsdfm demo`` session (configs/sessions/demo.yaml)."""
    from rsdfm.session.config import load_session_config

    return load_session_config("demo").zstd_level


def size_workloads(size: Size, rng: np.random.Generator, zstd_level: int) -> SizeWorkloads:
    """Every operation of one size on BEV-like maps, keyed by its ``times_s`` name; int8 + zstd at
    ``zstd_level`` and at :data:`FAST_ZSTD_LEVEL`."""
    import torch
    import torch.nn.functional as F

    from rsdfm import codec
    from rsdfm.codec.torch_ops import grid_sample_theta

    rows, cols = codec.grid_shape(size.grid)
    half = size.channels // 2
    tensors = {
        "high": bev_features(rng, half, rows, cols),
        "low": bev_features(rng, half, rows // size.window, cols // size.window),
    }
    header = codec.Header(
        sender=1,
        seq=7,
        stamp_ns=1_000_000_000,
        pose=SRC_POSE,
        altitude=60.0,
        grid=size.grid,
        window=size.window,
    )
    warp_input = bev_features(rng, size.channels, rows, cols)
    warp_torch_input = torch.from_numpy(warp_input)[None]
    theta = torch.from_numpy(grid_sample_theta(SRC_POSE, DST_POSE, size.grid)).float()[None]
    copies = {name: np.empty_like(array) for name, array in tensors.items()}
    warp_copy, warp_doubled, warped = (np.empty_like(warp_input) for _ in range(3))
    plan = codec.WarpPlan(SRC_POSE, DST_POSE, size.grid)
    messages = {quant: codec.encode(tensors, header, quant=quant) for quant in ("f32", "f16", "int8")}
    zstd_levels = {"int8+zstd": zstd_level, f"int8+zstd{FAST_ZSTD_LEVEL}": FAST_ZSTD_LEVEL}
    for kind, level in zstd_levels.items():
        messages[kind] = codec.encode(tensors, header, quant="int8", zstd_level=level)

    def torch_warp() -> torch.Tensor:
        with torch.no_grad():
            sampling = F.affine_grid(theta, list(warp_torch_input.shape), align_corners=False)
            return F.grid_sample(warp_torch_input, sampling, padding_mode="zeros", align_corners=False)

    def memcpy() -> None:
        for name, array in tensors.items():
            np.copyto(copies[name], array)

    functions: dict[str, Callable[[], Any]] = {
        "warp_crate": lambda: codec.warp(warp_input, SRC_POSE, DST_POSE, size.grid),
        "warp_plan_crate": lambda: codec.WarpPlan(SRC_POSE, DST_POSE, size.grid),
        "warp_crate_planned": lambda: plan.apply(warp_input, out=warped),
        "warp_torch_grid_sample": torch_warp,
        # The floor of any out-of-place warp: read the map once, write the output once.
        "memcpy_warp_input": lambda: np.copyto(warp_copy, warp_input),
        "stream_warp_input": lambda: np.multiply(warp_input, np.float32(2), out=warp_doubled),
        "memcpy_input": memcpy,
        "encode_int8_numpy": lambda: numpy_encode(tensors, header, quant="int8"),
    }

    def decoded(data: bytes) -> dict[str, np.ndarray]:
        return codec.decode(data).tensors

    for quant in ("int8", "f16", "f32"):
        functions[f"encode_{quant}"] = partial(codec.encode, tensors, header, quant=quant)
        functions[f"decode_{quant}"] = partial(decoded, messages[quant])
    for kind, level in zstd_levels.items():
        functions[f"encode_{kind.replace('+', '_')}"] = partial(
            codec.encode, tensors, header, quant="int8", zstd_level=level
        )
    functions["decode_int8_zstd"] = partial(decoded, messages["int8+zstd"])
    return SizeWorkloads(size, functions, messages, tensors, header, warp_input)


def vs_memcpy(times: Mapping[str, float]) -> dict[str, float]:
    """Each row's time over its memcpy, by operation."""
    return {row.operation: times[row.workload] / times[row.baseline] for row in ROWS}


def measure(repeats: int, threads: int, progress: bool = True) -> dict[str, Any]:
    """Time every size's workloads on ``threads`` threads, interleaved in the same rounds.

    Runs in a fresh process per thread count (see :func:`run`): the crate's rayon pool is created on its
    first parallel call and reads ``RAYON_NUM_THREADS`` then.
    """
    os.environ["RAYON_NUM_THREADS"] = str(threads)
    import torch

    torch.set_num_threads(threads)
    rng = np.random.default_rng(0)
    zstd_level = demo_zstd_level()
    per_size = {size.name: size_workloads(size, rng, zstd_level) for size in SIZES}
    load_before = os.getloadavg()[0]
    flat = {f"{name}/{workload}": fn for name, w in per_size.items() for workload, fn in w.functions.items()}
    samples = round_times(flat, repeats, progress)
    load_after = os.getloadavg()[0]
    results: dict[str, Any] = {"sizes": {}, "load_average_1min": [load_before, load_after]}
    for name, w in per_size.items():
        of_size = {workload: samples[f"{name}/{workload}"] for workload in w.functions}
        times = {workload: statistics.median(times) for workload, times in of_size.items()}
        fastest = {workload: min(times) for workload, times in of_size.items()}
        rows, cols = w.warp_input.shape[1:]
        full_bev_bytes = w.size.channels * rows * cols * 4
        torch_warp = w.functions["warp_torch_grid_sample"]()[0].numpy()
        results["sizes"][name] = {
            "times_s": times,
            "vs_memcpy": vs_memcpy(times),
            # Load from other processes only ever adds time: the fastest rounds show what the code can do.
            "fastest_times_s": fastest,
            "fastest_vs_memcpy": vs_memcpy(fastest),
            "wire_bytes": {quant: len(data) for quant, data in w.messages.items()},
            "wire_bytes_ratio": {quant: len(data) / full_bev_bytes for quant, data in w.messages.items()},
            "full_bev_fp32_bytes": full_bev_bytes,
            "checks": {
                "numpy_encode_bytes_identical": numpy_encode(w.tensors, w.header, quant="int8")
                == w.messages["int8"],
                "warp_max_abs_diff_vs_torch": float(np.abs(w.functions["warp_crate"]() - torch_warp).max()),
                "warp_plan_reused_identical": bool(
                    np.array_equal(w.functions["warp_crate_planned"](), w.functions["warp_crate"]())
                ),
            },
            "workload": {
                "message": {tensor: list(array.shape) for tensor, array in w.tensors.items()},
                "warp": list(w.warp_input.shape),
                "grid": list(w.size.grid),
            },
        }
    results["threads"] = {"torch": torch.get_num_threads(), "rayon": threads, "numpy": 1}
    results["zstd_level"] = zstd_level
    results["torch_version"] = torch.__version__
    return results


def run(repeats: int, threads: int, progress: bool = True) -> dict[str, Any]:
    """Measure every workload at both sizes on ``threads`` threads, and the crate's rows on one thread
    too (thread scaling); returns the JSON-ready results.

    Each thread count runs in its own fresh process, so that the crate's rayon pool and torch get that
    many threads; all ratios are to a memcpy timed in the same process and rounds.
    """
    by_threads = {}
    for n in sorted({1, threads}):
        with ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn")) as pool:
            by_threads[n] = pool.submit(measure, repeats, n, progress).result()
    main = by_threads[threads]
    paper = main["sizes"]["paper"]
    times = paper["times_s"]
    results: dict[str, Any] = {
        "warp_speedup_vs_torch": times["warp_torch_grid_sample"] / times["warp_crate"],
        "encode_int8_speedup_vs_numpy": times["encode_int8_numpy"] / times["encode_int8"],
        "encode_int8_vs_memcpy": times["encode_int8"] / times["memcpy_input"],
        "decode_int8_vs_memcpy": times["decode_int8"] / times["memcpy_input"],
        "wire_bytes_ratio_int8_zstd": paper["wire_bytes_ratio"]["int8+zstd"],
        "warp_crate_vs_memcpy": times["warp_crate"] / times["memcpy_warp_input"],
        "warp_torch_vs_memcpy": times["warp_torch_grid_sample"] / times["memcpy_warp_input"],
        "vs_memcpy": paper["vs_memcpy"],
        "wire_bytes_ratio": paper["wire_bytes_ratio"],
        "wire_bytes": paper["wire_bytes"],
        "full_bev_fp32_bytes": paper["full_bev_fp32_bytes"],
        "times_s": times,
        "targets": {row.operation: row.target for row in ROWS if row.target is not None},
        "checks": paper["checks"],
        "sizes": main["sizes"],
        "thread_scaling": {
            str(n): {
                name: {row.operation: size["vs_memcpy"][row.operation] for row in CRATE_ROWS}
                for name, size in result["sizes"].items()
            }
            for n, result in by_threads.items()
        },
        "thread_scaling_times_s": {
            str(n): {name: size["times_s"] for name, size in result["sizes"].items()}
            for n, result in by_threads.items()
        },
        "workload": {
            **paper["workload"],
            "zstd_level": main["zstd_level"],
            "features": "ReLU of 9x9 box-blurred Gaussian noise (synthetic; zstd gains on real maps differ)",
        },
        "threads": {**main["threads"], "set_by": "torch.set_num_threads and RAYON_NUM_THREADS"},
        "repeats": repeats,
        "machine": {
            "cpu": platform.processor() or platform.machine(),
            "cpus_available": len(os.sched_getaffinity(0)),
            "load_average_1min": main["load_average_1min"],
        },
        "versions": {
            "torch": main["torch_version"],
            "numpy": np.__version__,
            "python": platform.python_version(),
        },
    }
    return results


def format_table(results: Mapping[str, Any]) -> str:
    """The human-readable tables of one run: every row at both sizes, then the thread scaling."""
    lines = []
    for name, size in results["sizes"].items():
        times = size["times_s"]
        workload = size["workload"]
        lines.append(
            f"{name} sizes: message {workload['message']}, warp {workload['warp']} "
            f"({results['threads']['rayon']} threads, zstd level {results['workload']['zstd_level']}, "
            "the demo's)"
        )
        lines.append(
            f"{'operation':<24} {'ms':>8}   {'baseline':<19} {'ms':>8}   {'ratio':>7} {'fastest':>8}   target"
        )
        lines.append("-" * 96)
        for row in ROWS:
            ratio = size["vs_memcpy"][row.operation]
            target = ""
            if row.target is not None and name == "paper":
                target = f"≤ {row.target:g} {'met' if ratio <= row.target else 'MISSED'}"
            baseline = "memcpy of the map" if row.baseline == "memcpy_warp_input" else "memcpy of the input"
            fastest = size["fastest_vs_memcpy"][row.operation]
            lines.append(
                f"{row.operation:<24} {1e3 * times[row.workload]:>8.3f}   {baseline:<19} "
                f"{1e3 * times[row.baseline]:>8.3f}   {ratio:>7.3f} {fastest:>8.3f}   {target}"
            )
        lines.append("ratio: of the median times; fastest: of the fastest rounds (load only ever adds time)")
        lines.append(
            f"crate vs torch grid_sample {times['warp_torch_grid_sample'] / times['warp_crate']:.2f}×, "
            f"vs numpy int8 encode {times['encode_int8_numpy'] / times['encode_int8']:.2f}×"
        )
        for quant, ratio in size["wire_bytes_ratio"].items():
            lines.append(
                f"wire bytes / fp32 full BEV, {quant:<10} {ratio:8.4f}  ({size['wire_bytes'][quant]} bytes)"
            )
        checks = size["checks"]
        lines.append(
            f"checks: numpy bytes identical to the crate's: {checks['numpy_encode_bytes_identical']}; "
            f"warp max |crate − torch| = {checks['warp_max_abs_diff_vs_torch']:.2e}"
        )
        lines.append("")
    scaling = results["thread_scaling"]
    counts = list(scaling)
    lines.append("thread scaling, crate time / memcpy (memcpy on one thread, as numpy does it)")
    columns = [(size.name, n) for size in SIZES for n in counts]
    lines.append(f"{'operation':<24} " + " ".join(f"{f'{name} {n}T':>12}" for name, n in columns))
    for row in CRATE_ROWS:
        cells = " ".join(f"{scaling[n][name][row.operation]:>12.3f}" for name, n in columns)
        lines.append(f"{row.operation:<24} {cells}")
    lines.append("")
    for key in ("warp_crate_vs_memcpy", "encode_int8_vs_memcpy", "decode_int8_vs_memcpy"):
        lines.append(f"{key:<32} {results[key]:8.3f}")
    threads = results["threads"]
    lines.append(
        f"threads: torch {threads['torch']}, rayon {threads['rayon']}, numpy 1; "
        f"median of {results['repeats']} rounds; 1-min load average "
        f"{results['machine']['load_average_1min'][0]:.2f} → {results['machine']['load_average_1min'][1]:.2f}"
    )
    return "\n".join(lines)
