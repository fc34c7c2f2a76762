"""HLFDC: shapes, locality of the high branch, globality of the low branch, the transmission ratio."""

from __future__ import annotations

import pytest
import torch

from rsdfm.config import HlfdcConfig
from rsdfm.models.hlfdc import (
    HlfdcEncoder,
    LowFrequencyUpsampler,
    collaborative_features,
    transmission_ratio,
    window_merge,
    window_partition,
)

CHANNELS = 16


def test_window_partition_round_trips() -> None:
    x = torch.randn(2, 3, 8, 12)
    tokens = window_partition(x, 4)
    assert tokens.shape == (2 * 2 * 3, 16, 3)
    # Window (0, 1) of item 0 holds rows 0..3, columns 4..7, row-major.
    torch.testing.assert_close(tokens[1].T.reshape(3, 4, 4), x[0, :, 0:4, 4:8])
    torch.testing.assert_close(window_merge(tokens, 2, 8, 12, 4), x)


@pytest.mark.parametrize(("window", "ratio"), [(1, 1.0), (2, 0.625), (4, 0.53125)])
def test_shapes_and_transmission_ratio_from_the_sent_tensors(window: int, ratio: float) -> None:
    encoder = HlfdcEncoder(CHANNELS, HlfdcConfig(window=window, num_heads=2))
    bev = torch.randn(2, CHANNELS, 16, 16)
    message = encoder(bev)
    assert message["high"].shape == (2, CHANNELS // 2, 16, 16)
    assert message["low"].shape == (2, CHANNELS // 2, 16 // window, 16 // window)
    assert transmission_ratio(message, bev.shape) == pytest.approx(ratio)  # 0.5 + 0.5 / M²
    fused = collaborative_features(message, LowFrequencyUpsampler(CHANNELS // 2, window))
    assert fused.shape == bev.shape


def test_high_branch_is_local_to_its_window_and_low_branch_is_global() -> None:
    torch.manual_seed(0)
    encoder = HlfdcEncoder(CHANNELS, HlfdcConfig(window=4, num_heads=2)).eval()
    bev = torch.randn(1, CHANNELS, 16, 16)
    changed = bev.clone()
    changed[0, :, 5, 6] += torch.randn(CHANNELS)  # inside window (1, 1): rows 4..7, columns 4..7
    before, after = encoder(bev), encoder(changed)
    moved = (before["high"] - after["high"]).abs().sum(dim=1)[0] > 1e-6
    expected = torch.zeros(16, 16, dtype=torch.bool)
    expected[4:8, 4:8] = True
    assert torch.equal(moved, expected)
    assert ((before["low"] - after["low"]).abs().sum(dim=1) > 1e-6).all()


@pytest.mark.parametrize("window", [2, 3, 4, 8])
def test_upsampler_restores_full_resolution(window: int) -> None:
    low = torch.randn(2, 4, 3, 5)
    assert LowFrequencyUpsampler(4, window)(low).shape == (2, 4, 3 * window, 5 * window)


def test_full_exchange_message_is_its_own_collaborative_feature() -> None:
    bev = torch.randn(1, CHANNELS, 8, 8)
    assert collaborative_features({"full": bev}, None) is bev
    assert transmission_ratio({"full": bev}, bev.shape) == 1.0


@pytest.mark.parametrize(("cells", "window"), [(30, 4), (30, 8), (100, 32), (7, 3)])
def test_a_window_that_does_not_divide_the_grid_pads_it_to_whole_windows(cells: int, window: int) -> None:
    """``high`` stays on the grid; ``low`` has ⌈Y/M⌉ × ⌈X/M⌉ cells, the last ones partial windows whose
    pooled input is the mean of the grid's own cells in them (the pad is no data)."""
    torch.manual_seed(1)
    encoder = HlfdcEncoder(CHANNELS, HlfdcConfig(window=window, num_heads=2)).eval()
    bev = torch.randn(1, CHANNELS, cells, cells)
    message = encoder(bev)
    coarse = -(-cells // window)
    assert message["high"].shape == (1, CHANNELS // 2, cells, cells)
    assert message["low"].shape == (1, CHANNELS // 2, coarse, coarse)
    fused = collaborative_features(message, LowFrequencyUpsampler(CHANNELS // 2, window))
    assert fused.shape == bev.shape
    # The low branch sees the partial corner window as the mean of its real cells, computed by hand.
    seen: list[torch.Tensor] = []
    handle = encoder.low_attention.register_forward_pre_hook(lambda _, args: seen.append(args[0]))
    encoder(bev)
    handle.remove()
    start = (coarse - 1) * window
    torch.testing.assert_close(seen[0][0, -1], bev[0, :, start:, start:].mean(dim=(1, 2)))


def test_a_padded_window_attends_as_its_cells_padded_with_zeros() -> None:
    """The high branch of a partial window is that of the window completed with zeros (Swin's pad)."""
    torch.manual_seed(2)
    encoder = HlfdcEncoder(CHANNELS, HlfdcConfig(window=4, num_heads=2)).eval()
    bev = torch.randn(1, CHANNELS, 6, 6)
    padded = torch.zeros(1, CHANNELS, 8, 8)
    padded[..., :6, :6] = bev
    torch.testing.assert_close(encoder(bev)["high"], encoder(padded)["high"][..., :6, :6])


def test_the_coarse_grid_of_a_padded_low_map_is_where_its_windows_are() -> None:
    """30 cells of 5 m pooled by 4: 8 coarse cells of 20 m from x_min, the last reaching 10 m past x_max.
    A sender 20 m ahead (in x) of the receiver: its coarse column c lands in the receiver's c + 1."""
    from rsdfm.codec.torch_ops import warp_tensor
    from rsdfm.geometry import BevGrid
    from rsdfm.models.message import tensor_grid

    grid = BevGrid.square(75.0, 5.0)
    coarse = tensor_grid("low", grid, 4)
    assert coarse.as_tuple() == (-75.0, 85.0, -75.0, 85.0, 20.0) and coarse.shape == (8, 8)
    low = torch.zeros(1, 8, 8)
    low[0, 3, 2] = 1.0
    moved = warp_tensor(low, (20.0, 0.0, 0.0), (0.0, 0.0, 0.0), coarse.as_tuple())
    expected = torch.zeros(1, 8, 8)
    expected[0, 3, 3] = 1.0
    torch.testing.assert_close(moved, expected)
