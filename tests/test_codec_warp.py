"""The crate's SE(2) warp (docs/design.md §5): the torch oracle, exact cases, and its adjoint."""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from rsdfm import codec
from rsdfm.codec.torch_ops import grid_sample_theta


def torch_warp(features: np.ndarray, src_pose, dst_pose, grid) -> np.ndarray:
    """The oracle: affine_grid + grid_sample(align_corners=False, zeros) in float64."""
    maps = torch.from_numpy(features.astype(np.float64))[None]
    theta = torch.from_numpy(grid_sample_theta(src_pose, dst_pose, grid))[None]
    sampling = F.affine_grid(theta, list(maps.shape), align_corners=False)
    out = F.grid_sample(maps, sampling, mode="bilinear", padding_mode="zeros", align_corners=False)
    return out[0].numpy()


def random_case(rng: np.random.Generator):
    """A random grid (rows ≠ cols, off-centre), features on it, and two poses a few cells to a grid apart."""
    resolution = float(rng.uniform(0.25, 1.5))
    rows, cols = (int(n) for n in rng.integers(5, 40, size=2))
    x_min, y_min = (float(v) for v in rng.uniform(-30, 0, size=2))
    grid = (x_min, x_min + cols * resolution, y_min, y_min + rows * resolution, resolution)
    extent = max(rows, cols) * resolution
    dst = (*rng.uniform(-50, 50, size=2), rng.uniform(-np.pi, np.pi))
    src = (
        dst[0] + rng.uniform(-0.5, 0.5) * extent,
        dst[1] + rng.uniform(-0.5, 0.5) * extent,
        rng.uniform(-4, 4),
    )
    features = rng.standard_normal((int(rng.integers(1, 6)), rows, cols))
    return features, tuple(map(float, src)), tuple(map(float, dst)), grid


@pytest.mark.parametrize("seed", range(12))
def test_warp_matches_grid_sample_for_random_poses(seed: int) -> None:
    rng = np.random.default_rng(seed)
    features, src, dst, grid = random_case(rng)
    expected = torch_warp(features, src, dst, grid)

    out32 = codec.warp(features.astype(np.float32), src, dst, grid)
    assert out32.dtype == np.float32 and out32.shape == features.shape
    assert np.abs(out32 - expected).max() <= 1e-5

    out64 = codec.warp(features, src, dst, grid)
    assert out64.dtype == np.float64
    assert np.abs(out64 - expected).max() <= 1e-10


def test_warp_of_the_same_pose_is_the_identity(rng: np.random.Generator, small_grid) -> None:
    features = rng.standard_normal((3, 24, 32)).astype(np.float32)
    assert np.array_equal(codec.warp(features, (0, 0, 0), (0, 0, 0), small_grid), features)
    pose = (31.7, -8.2, 2.4)
    np.testing.assert_allclose(codec.warp(features, pose, pose, small_grid), features, rtol=0, atol=1e-5)


@pytest.mark.parametrize("axis", ["x", "y"])
def test_one_cell_translation_is_an_exact_shift(rng: np.random.Generator, small_grid, axis: str) -> None:
    features = rng.standard_normal((2, 24, 32)).astype(np.float32)
    res = small_grid[4]
    dst = (5.0, -3.0, 0.0)
    # The sender stands one cell further along +x (or +y): its cell k is the receiver's cell k + 1.
    src = (dst[0] + res, dst[1], 0.0) if axis == "x" else (dst[0], dst[1] + res, 0.0)
    out = codec.warp(features, src, dst, small_grid)
    if axis == "x":
        assert np.array_equal(out[:, :, 1:], features[:, :, :-1])
        assert not out[:, :, 0].any()
    else:
        assert np.array_equal(out[:, 1:, :], features[:, :-1, :])
        assert not out[:, 0, :].any()


def test_far_away_sender_gives_zeros(rng: np.random.Generator, small_grid) -> None:
    features = rng.standard_normal((2, 24, 32)).astype(np.float32)
    assert not codec.warp(features, (500.0, 0.0, 0.3), (0.0, 0.0, 0.0), small_grid).any()


@pytest.mark.parametrize("seed", range(4))
def test_adjoint_passes_the_dot_product_test(seed: int) -> None:
    rng = np.random.default_rng(100 + seed)
    features, src, dst, grid = random_case(rng)
    other = rng.standard_normal(features.shape)
    lhs = np.vdot(codec.warp(features, src, dst, grid), other)
    rhs = np.vdot(features, codec.warp_adjoint(other, src, dst, grid))
    assert lhs == pytest.approx(rhs, rel=1e-12, abs=1e-12)


def test_adjoint_is_the_transpose_of_the_warp_matrix() -> None:
    grid = (-3.0, 3.0, -2.0, 2.5, 0.75)  # 6 rows × 8 columns
    src, dst = (0.4, -0.9, 0.6), (-0.3, 0.2, -0.2)
    cells = 6 * 8
    basis = np.eye(cells).reshape(cells, 6, 8)
    # Every basis map is one channel: column k of the matrix is warp(e_k).
    forward = codec.warp(basis, src, dst, grid).reshape(cells, cells).T
    adjoint = codec.warp_adjoint(basis, src, dst, grid).reshape(cells, cells).T
    assert np.abs(forward).sum() > 0
    np.testing.assert_allclose(adjoint, forward.T, rtol=0, atol=1e-14)


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_quarter_turn_is_an_exact_index_permutation(rng: np.random.Generator, dtype) -> None:
    """Worked from docs/design.md §5 alone, not from relative_se2 or the grid_sample oracle.

    T = G_dst⁻¹ ∘ G_src is a rotation by +π/2, so receiver point p = (x, y) samples the sender map at
    T⁻¹ p = (y, −x). On the symmetric 8 × 8 grid (centres at ±0.5 … ±3.5 m) the receiver cell (r, c)
    has y = r − 3.5, x = c − 3.5, hence sender column r and sender row 7 − c: out[r, c] = f[7 − c, r].
    The opposite rotation would give f[c, 7 − r].
    """
    grid = (-4.0, 4.0, -4.0, 4.0, 1.0)
    features = rng.standard_normal((3, 8, 8)).astype(dtype)
    out = codec.warp(features, (0.0, 0.0, np.pi / 2), (0.0, 0.0, 0.0), grid)
    rows, cols = np.meshgrid(np.arange(8), np.arange(8), indexing="ij")
    np.testing.assert_array_equal(out, features[:, 7 - cols, rows])
    # One feature at the sender's (x, y) = (3.5, 0.5), ahead of it: the sender faces the world's +y, so the
    # receiver (at the same place, facing +x) has it at (−0.5, 3.5), i.e. row 7, column 3.
    impulse = np.zeros((1, 8, 8), dtype)
    impulse[0, 4, 7] = 1.0
    expected = np.zeros_like(impulse)
    expected[0, 7, 3] = 1.0
    np.testing.assert_array_equal(codec.warp(impulse, (0.0, 0.0, np.pi / 2), (0.0, 0.0, 0.0), grid), expected)


def test_the_extension_checks_the_grid_before_planning_the_warp() -> None:
    """A map that does not fit the grid fails before any per-cell work: even a grid of 2^26 cells and a
    non-finite pose (which the plan would reject) report the shape mismatch."""
    from rsdfm import _codec

    features = np.zeros((1, 2, 2), np.float32)
    for grid in ((0.0, 8000.0, 0.0, 8000.0, 1.0), (0.0, 3.0, 0.0, 2.0, 1.0)):
        with pytest.raises(codec.CodecError, match="do not match the grid"):
            _codec.warp(features, (np.nan, 0.0, 0.0), (0.0, 0.0, 0.0), grid)
        with pytest.raises(codec.CodecError, match="do not match the grid"):
            _codec.warp_adjoint(features, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), grid)


def test_warp_rejects_bad_arguments(small_grid) -> None:
    features = np.zeros((2, 24, 32), np.float32)
    with pytest.raises(ValueError, match="3-D"):
        codec.warp(features[0], (0, 0, 0), (0, 0, 0), small_grid)
    with pytest.raises(ValueError, match="grid"):
        codec.warp(features[:, :-1], (0, 0, 0), (0, 0, 0), small_grid)
    with pytest.raises(ValueError, match="src_pose must be 3 numbers"):
        codec.warp(features, (0, 0), (0, 0, 0), small_grid)
    with pytest.raises(ValueError, match="grid must be 5 numbers"):
        codec.warp_adjoint(features, (0, 0, 0), (0, 0, 0), small_grid[:4])
    with pytest.raises(ValueError, match="finite"):
        codec.warp(features, (0, np.nan, 0), (0, 0, 0), small_grid)


def test_warp_takes_non_contiguous_and_integer_input(rng: np.random.Generator, small_grid) -> None:
    features = rng.standard_normal((24, 32, 3)).astype(np.float32).transpose(2, 0, 1)
    src, dst = (1.0, 2.0, 0.3), (0.0, 0.5, -0.1)
    expected = codec.warp(np.ascontiguousarray(features), src, dst, small_grid)
    assert np.array_equal(codec.warp(features, src, dst, small_grid), expected)
    ints = np.ones((1, 24, 32), np.int64)
    assert codec.warp(ints, src, dst, small_grid).dtype == np.float32


# --- warp plans and caller-provided outputs -----------------------------------------------------------


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_a_plan_warps_every_map_of_its_pose_pair_as_warp_does(rng: np.random.Generator, dtype) -> None:
    features, src, dst, grid = random_case(rng)
    plan = codec.WarpPlan(src, dst, grid)
    assert (plan.src_pose, plan.dst_pose, plan.grid) == (src, dst, grid)
    assert plan.shape == features.shape[1:]
    for channels in (features.shape[0], 1, 7):  # one plan, maps of any channel count, again and again
        maps = rng.standard_normal((channels, *features.shape[1:])).astype(dtype)
        warped = plan.apply(maps)
        assert warped.dtype == dtype
        assert np.array_equal(warped, codec.warp(maps, src, dst, grid))
        assert np.array_equal(plan.apply_adjoint(maps), codec.warp_adjoint(maps, src, dst, grid))


def test_warps_write_into_out_and_return_it(rng: np.random.Generator, small_grid) -> None:
    features = rng.standard_normal((3, 24, 32)).astype(np.float32)
    src, dst = (1.0, 2.0, 0.3), (0.0, 0.5, -0.1)
    plan = codec.WarpPlan(src, dst, small_grid)
    runs = {
        "warp": (lambda out: codec.warp(features, src, dst, small_grid, out=out), plan.apply(features)),
        "warp_adjoint": (
            lambda out: codec.warp_adjoint(features, src, dst, small_grid, out=out),
            plan.apply_adjoint(features),
        ),
        "apply": (lambda out: plan.apply(features, out=out), plan.apply(features)),
        "apply_adjoint": (lambda out: plan.apply_adjoint(features, out=out), plan.apply_adjoint(features)),
    }
    for name, (run, expected) in runs.items():
        out = np.full(features.shape, np.nan, np.float32)  # every value must be overwritten
        assert run(out) is out, name
        assert np.array_equal(out, expected), name
    # The receiver cells that sample nothing are written as zeros too, not left as they were.
    far = np.full(features.shape, np.nan, np.float32)
    codec.warp(features, (500.0, 0.0, 0.0), dst, small_grid, out=far)
    assert not far.any()


def test_out_must_fit_the_result_and_be_safe_to_write(rng: np.random.Generator, small_grid) -> None:
    features = rng.standard_normal((2, 24, 32)).astype(np.float32)
    plan = codec.WarpPlan((1.0, 2.0, 0.3), (0.0, 0.5, -0.1), small_grid)
    read_only = np.zeros_like(features)
    read_only.flags.writeable = False
    wide = np.zeros((2, 24, 64), np.float32)
    bad = {
        "3-D float32": np.zeros(features.shape, np.float64),
        "shape": np.zeros((3, 24, 32), np.float32),
        "C-contiguous": wide[:, :, ::2],
        "written": read_only,
        "shares memory": features,
    }
    for problem, out in bad.items():
        with pytest.raises(codec.InvalidArgumentError, match=problem):
            plan.apply(features, out=out)
    with pytest.raises(codec.InvalidArgumentError, match="3-D float64"):
        plan.apply_adjoint(features.astype(np.float64), out=np.zeros(features.shape, np.float32))
    with pytest.raises(ValueError, match="3-D float32"):
        codec.warp(features, (0, 0, 0), (0, 0, 0), small_grid, out=[[[0.0]]])


def test_out_may_not_alias_the_input_through_another_object(rng: np.random.Generator, small_grid) -> None:
    """Two arrays over the same memory that numpy does not know are related (torch's views): compared by
    address, and a partial overlap is refused as a full one is."""
    storage = torch.from_numpy(rng.standard_normal((4, 24, 32)).astype(np.float32))
    maps, overlapping = storage[:2].numpy(), storage[1:3].numpy()
    assert maps.base is not overlapping.base
    plan = codec.WarpPlan((1.0, 2.0, 0.3), (0.0, 0.5, -0.1), small_grid)
    with pytest.raises(codec.InvalidArgumentError, match="shares memory"):
        plan.apply(maps, out=overlapping)
    beside = storage[2:].numpy()  # the same storage, no shared element: allowed
    assert plan.apply(maps, out=beside) is beside
    assert np.array_equal(beside, plan.apply(storage[:2].numpy()))


def test_a_plan_checks_its_arguments_and_the_maps(small_grid) -> None:
    with pytest.raises(codec.InvalidArgumentError, match="finite"):
        codec.WarpPlan((0.0, np.inf, 0.0), (0.0, 0.0, 0.0), small_grid)
    with pytest.raises(codec.InvalidArgumentError, match="dst_pose must be 3 numbers"):
        codec.WarpPlan((0.0, 0.0, 0.0), (0.0, 0.0), small_grid)
    with pytest.raises(codec.InvalidArgumentError, match="grid must be 5 numbers"):
        codec.WarpPlan((0.0, 0.0, 0.0), (0.0, 0.0, 0.0), small_grid[:4])
    plan = codec.WarpPlan((0.0, 0.0, 0.0), (1.0, 0.0, 0.0), small_grid)
    with pytest.raises(codec.InvalidArgumentError, match="do not match the grid"):
        plan.apply(np.zeros((1, 32, 24), np.float32))
    with pytest.raises(codec.InvalidArgumentError, match="3-D"):
        plan.apply_adjoint(np.zeros((24, 32), np.float32))
    assert "WarpPlan(src_pose=(0.0, 0.0, 0.0), dst_pose=(1.0, 0.0, 0.0)" in repr(plan)


# The importing thread joins rayon's pool when it has two or more threads (crates/rsdfm-codec-py:
# `join_rayon_pool`); a call from any other thread must still be served, with one pool thread or more.
THREADED_CALLS = """
import sys, threading
import numpy as np
from rsdfm import codec
grid = (-20.0, 20.0, -20.0, 20.0, 0.5)
maps = np.random.default_rng(0).standard_normal((16, 80, 80)).astype(np.float32)
header = codec.Header(sender=1, seq=0, stamp_ns=0, pose=(0.0, 0.0, 0.0), altitude=30.0, grid=grid, window=4)

def calls():
    warped = codec.warp(maps, (3.0, -2.0, 0.4), (0.0, 1.0, -0.2), grid)
    decoded = codec.decode(codec.encode({"high": warped}, header, quant="int8")).tensors["high"]
    return warped, decoded

want = calls()
results = []
workers = [threading.Thread(target=lambda: results.append(calls()), daemon=True) for _ in range(3)]
for worker in workers:
    worker.start()
mine = calls()
for worker in workers:
    worker.join(timeout=60)
assert not any(worker.is_alive() for worker in workers), "a call from another thread never finished"
for got in [mine, *results]:
    assert all(np.array_equal(a, b) for a, b in zip(got, want))
print(len(results))
"""


@pytest.mark.parametrize("threads", ["1", "2"])
def test_calls_from_other_threads_finish_with_any_pool_size(threads: str) -> None:
    env = {**os.environ, "RAYON_NUM_THREADS": threads}
    done = subprocess.run(
        [sys.executable, "-c", THREADED_CALLS], env=env, capture_output=True, text=True, timeout=120
    )
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "3"
