"""V2X-ViT's fidelity: a cell attends only to the agents whose warped map covers it (the ROI mask), each
window branch carries a relative position bias that can decide what a cell attends to, and each branch
has the heads its config gives it."""

from __future__ import annotations

import pytest
import torch

from rsdfm.baselines import register_baselines
from rsdfm.baselines.v2xvit import WindowAttention, relative_position_index
from rsdfm.config import load_config
from rsdfm.errors import UsageError
from rsdfm.models import build_model


@pytest.fixture(scope="module", autouse=True)
def registered() -> None:
    register_baselines()


def test_a_cell_off_a_peer_s_view_is_fused_as_if_the_peer_were_absent() -> None:
    # Windows of one cell: nothing moves between cells, so a cell's output depends on its agents alone.
    config = load_config("tiny", ("model.collaboration.method=v2xvit", "model.collaboration.windows=[1]"))
    torch.manual_seed(0)
    fusion = build_model(config).eval().collaboration
    rows, cols = config.grid.long_grid.shape
    generator = torch.Generator().manual_seed(4)
    bev, peer = (torch.randn(1, config.model.channels, rows, cols, generator=generator) for _ in range(2))
    covered = torch.zeros(rows, cols, dtype=torch.bool)
    covered[: rows // 2, 1:] = True  # the peer's view reaches half of the ego's grid, not along a row
    peer = peer * covered  # off its view the crate's warp wrote zeros
    with torch.no_grad():
        fused, alone = fusion.fuse(bev, [{"full": peer}]), fusion.fuse(bev, [])
    torch.testing.assert_close(fused[..., ~covered], alone[..., ~covered], atol=1e-5, rtol=1e-5)
    assert (fused[..., covered] - alone[..., covered]).abs().amax(dim=1).gt(1e-3).all()  # the peer counts


def test_the_relative_position_index_depends_on_the_offset_only() -> None:
    index = relative_position_index(3)
    cell = {(r, c): 3 * r + c for r in range(3) for c in range(3)}
    assert index.shape == (9, 9) and set(index.flatten().tolist()) == set(range(25))
    assert index[cell[0, 0], cell[1, 2]] == index[cell[1, 0], cell[2, 2]]  # (Δrow, Δcol) = (1, 2)
    assert index[cell[0, 0], cell[1, 2]] != index[cell[0, 0], cell[2, 1]]  # (2, 1): rows, cols not swapped
    assert len({int(index[i, i]) for i in range(9)}) == 1


def test_the_position_bias_decides_what_a_cell_of_a_window_attends_to() -> None:
    torch.manual_seed(0)
    attention = WindowAttention(8, num_heads=2, window=2)
    maps = torch.randn(1, 4, 6, 8)  # [M, Y, X, C]
    with torch.no_grad():
        attention.position_bias.zero_()
        attention.position_bias[int(relative_position_index(2)[0, 0])] = 1e4  # offset (0, 0): itself
        to_itself = attention(maps)
        values = attention.attention.qkv(maps)[..., 16:]  # each cell's own value
        torch.testing.assert_close(to_itself, attention.attention.out(values), atol=1e-5, rtol=1e-5)
        attention.position_bias.zero_()
        assert (attention(maps) - to_itself).abs().max() > 1e-2


def test_each_window_branch_has_the_heads_its_config_gives_it() -> None:
    overrides = (
        "model.collaboration.method=v2xvit",
        "model.collaboration.windows=[2, 4]",
        "model.collaboration.window_heads=[4, 2]",
    )
    fusion = build_model(load_config("tiny", overrides)).collaboration
    branches = fusion.layers[0].window_attention.branches
    assert [branch.attention.num_heads for branch in branches] == [4, 2]
    assert [tuple(branch.position_bias.shape) for branch in branches] == [(9, 4), (49, 2)]
    with pytest.raises(UsageError, match="window_heads"):
        load_config("tiny", (*overrides[:2], "model.collaboration.window_heads=[4]"))
