"""DHD's protocol's pieces: the egos' maps fused in the rig frame by the crate's warp (vectors rotated into
it), ids read onto DHD's grid, and DHD's layout (rows along x)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from rsdfm.geometry import BevGrid
from rsdfm.train.dhd_protocol import DHD_GRID, dhd_layout, fuse_in_rig, on_grid, rotate_vectors

GRID = BevGrid.square(10.0, 1.0)  # 20 × 20
# An ego whose ground frame is the rig's turned by 90° and moved by (3, −2): its cell (row 8, col 13),
# the point (3.5, −1.5) in its frame, is the world point (4.5, 1.5), the rig's cell (row 11, col 14).
EGO = torch.tensor([[3.0, -2.0, math.pi / 2]])
RIG = np.array([0.0, 0.0, 0.0])


def ego_outputs() -> dict[str, torch.Tensor]:
    """One ego's maps: a vehicle at its cell (8, 13), offsets towards it from the cells beside it."""
    segmentation = torch.zeros(1, 2, 20, 20)
    segmentation[0, 0] = 5.0
    segmentation[0, :, 8, 13] = torch.tensor([0.0, 5.0])
    centerness = torch.zeros(1, 1, 20, 20)
    centerness[0, 0, 8, 13] = 1.0
    offset = torch.zeros(1, 2, 20, 20)
    offset[0, :, 8, 14] = torch.tensor([-1.0, 0.0])  # one cell along its x: back to the vehicle
    flow = torch.zeros(1, 3, 2, 20, 20)
    flow[0, 1, :, 8, 13] = torch.tensor([0.0, 2.0])  # it came from two cells along its y
    return {
        "seg.segmentation": segmentation,
        "seg.centerness": centerness,
        "seg.offset": offset,
        "pred.segmentation": segmentation[:, None].expand(1, 3, 2, 20, 20).clone(),
        "pred.flow": flow,
    }


def test_rotate_vectors_turns_each_frames_vectors_by_its_angle() -> None:
    vectors = torch.zeros(2, 3, 2, 4, 5)
    vectors[:, :, 0] = 1.0  # (1, 0) everywhere
    turned = rotate_vectors(vectors, torch.tensor([math.pi / 2, math.pi]))
    torch.testing.assert_close(turned[0, :, :, 1, 2], torch.tensor([[0.0, 1.0]] * 3), atol=1e-6, rtol=0)
    torch.testing.assert_close(turned[1, :, :, 1, 2], torch.tensor([[-1.0, 0.0]] * 3), atol=1e-6, rtol=0)


def test_an_egos_maps_land_in_the_rig_frame_with_their_vectors_turned() -> None:
    fused = fuse_in_rig(ego_outputs(), EGO, RIG, GRID)
    classes = fused["seg.segmentation"].argmax(dim=1)[0]
    assert classes[11, 14] == 1 and classes.sum() == 1
    assert float(fused["seg.centerness"][0, 0, 11, 14]) == pytest.approx(1.0, abs=1e-5)
    # The ego's (−1, 0) at its cell (8, 14) is the world point (4.5, 2.5), the rig's cell (12, 14), and
    # points back to the vehicle: (0, −1) in the rig's cells.
    torch.testing.assert_close(
        fused["seg.offset"][0, :, 12, 14], torch.tensor([0.0, -1.0]), atol=1e-5, rtol=0
    )
    torch.testing.assert_close(
        fused["pred.flow"][0, 1, :, 11, 14], torch.tensor([-2.0, 0.0]), atol=1e-5, rtol=0
    )
    # The rig's cell (19, 0), the point (−9.5, 9.5), is beyond the ego's grid: background.
    assert fused["seg.segmentation"][0, :, 19, 0].exp().tolist() == pytest.approx([1.0, 1e-12])


def test_egos_are_averaged_where_they_overlap() -> None:
    one = ego_outputs()
    other = {name: torch.zeros_like(maps) for name, maps in one.items()}
    other["seg.segmentation"][:, 0] = 5.0  # sees nothing there
    both = {name: torch.cat([one[name], other[name]]) for name in one}
    fused = fuse_in_rig(both, torch.cat([EGO, EGO]), RIG, GRID)
    assert float(fused["seg.centerness"][0, 0, 11, 14]) == pytest.approx(0.5, abs=1e-5)
    probability = fused["seg.segmentation"][0, 1, 11, 14].exp()
    expected = (torch.tensor([0.0, 5.0]).softmax(0)[1] + torch.tensor([5.0, 0.0]).softmax(0)[1]) / 2
    torch.testing.assert_close(probability, expected, atol=1e-5, rtol=0)


def test_ids_are_read_onto_dhds_grid_and_laid_out_with_rows_along_x() -> None:
    coarse = BevGrid.square(50.0, 1.0)
    ids = torch.zeros(1, 100, 100, dtype=torch.int64)
    ids[0, 60, 30] = 7  # x ∈ [−20, −19), y ∈ [10, 11)
    fine = on_grid(ids, coarse, DHD_GRID)
    rows, cols = torch.nonzero(fine[0] == 7, as_tuple=True)
    xs, ys = DHD_GRID.cell_centres()
    assert sorted({float(xs[c]) for c in cols}) == [-19.75, -19.25] and sorted(
        {float(ys[r]) for r in rows}
    ) == [10.25, 10.75]
    assert on_grid(ids, coarse, coarse) is ids
    laid_out = dhd_layout(fine)[0]
    assert laid_out[int((-19.75 + 50) / 0.5), int((10.25 + 50) / 0.5)] == 7  # [x index, y index]
    # Cells beyond the source grid read 0.
    small = on_grid(torch.ones(1, 20, 20, dtype=torch.int64), GRID, DHD_GRID)
    assert small[0, 0, 0] == 0 and small[0, 100, 100] == 1
