"""BEV targets, ground-frame boxes, image resizing and batching."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch

from rsdfm.data import AirCoDataset, DataConfig, boxes_in_ground_frame, collate
from rsdfm.data.targets import rasterise_boxes
from rsdfm.geometry import BevGrid, box_corners_xy, world_to_ground_points

FIXTURE = Path(__file__).resolve().parents[1] / "fixtures" / "airco-tiny"
GRID = BevGrid(-6.0, 6.0, -3.0, 9.0, 1.0)  # X ≠ Y origin, so swapped axes fail


def test_rasterise_axis_aligned_and_rotated_boxes() -> None:
    # A 4 m (along x) × 2 m box centred at (1, 2) covers cell centres x ∈ {-0.5, …, 2.5}, y ∈ {1.5, 2.5}.
    box = np.array([[1.0, 2.0, 0.5, 2.0, 4.0, 1.0, 0.0, 0, 0]])
    grid_map = rasterise_boxes(GRID, box, np.array([7]))
    rows, cols = np.nonzero(grid_map)
    xs, ys = GRID.cell_centres()
    assert sorted(set(xs[cols])) == [-0.5, 0.5, 1.5, 2.5] and sorted(set(ys[rows])) == [1.5, 2.5]
    assert set(grid_map[rows, cols]) == {7}
    # Rotated by 90°: the long side now runs along y.
    rotated = box.copy()
    rotated[0, 6] = math.pi / 2
    rows, cols = np.nonzero(rasterise_boxes(GRID, rotated, np.array([1])))
    assert sorted(set(xs[cols])) == [0.5, 1.5] and sorted(set(ys[rows])) == [0.5, 1.5, 2.5, 3.5]


def test_a_box_smaller_than_a_cell_marks_the_cell_of_its_centre() -> None:
    box = np.array([[0.3, 4.2, 0.5, 0.2, 0.2, 1.0, 0.4, 0, 0]])
    rows, cols = np.nonzero(rasterise_boxes(GRID, box, np.array([1])))
    assert list(zip(rows.tolist(), cols.tolist(), strict=True)) == [(7, 6)]


def test_boxes_in_ground_frame_matches_point_transform_and_accepts_torch() -> None:
    rng = np.random.default_rng(0)
    boxes = rng.uniform(-50, 50, size=(6, 9))
    pose = (12.0, -7.0, 2.5)
    local = boxes_in_ground_frame(boxes, pose)
    np.testing.assert_allclose(local[:, :2], world_to_ground_points(boxes[:, :2], pose))
    np.testing.assert_allclose(local[:, 2:6], boxes[:, 2:6])
    heading = np.stack([np.cos(boxes[:, 6]), np.sin(boxes[:, 6])], axis=1)
    rotated = world_to_ground_points(heading, (0.0, 0.0, pose[2]))
    np.testing.assert_allclose(local[:, 6], np.arctan2(rotated[:, 1], rotated[:, 0]), atol=1e-9)
    np.testing.assert_allclose(local[:, 7:], world_to_ground_points(boxes[:, 7:], (0.0, 0.0, pose[2])))
    as_torch = boxes_in_ground_frame(torch.from_numpy(boxes), pose)
    np.testing.assert_allclose(as_torch.numpy(), local)


def test_box_corners_are_counter_clockwise_from_front_left_with_length_along_the_heading() -> None:
    # Heading +y (yaw = π/2): the 4 m length runs along y, the 2 m width along x.
    corners = box_corners_xy(np.array([[1.0, 2.0], [0.0, 0.0]]), [4.0, 2.0], [2.0, 1.0], [math.pi / 2, 0.0])
    np.testing.assert_allclose(corners[0], [[0, 4], [0, 0], [2, 0], [2, 4]], atol=1e-12)
    np.testing.assert_allclose(corners[1], [[1, 0.5], [-1, 0.5], [-1, -0.5], [1, -0.5]], atol=1e-12)
    x, y = corners[..., 0], corners[..., 1]
    signed_area = 0.5 * (x * np.roll(y, -1, axis=1) - np.roll(x, -1, axis=1) * y).sum(axis=1)
    np.testing.assert_allclose(signed_area, [8.0, 2.0])  # positive: counter-clockwise seen from +z


@pytest.fixture(scope="module")
def sample() -> dict:
    dataset = AirCoDataset(FIXTURE, "train", DataConfig())
    return dataset[len(dataset) // 2]


def test_targets_agree_with_boxes_in_every_uav_frame(sample: dict) -> None:
    config = DataConfig()
    grid, present = config.grid, config.past_frames
    instance = sample["bev"]["instance"].numpy()
    offset = sample["bev"]["offset"].numpy()
    assert instance.shape == (5, config.time_steps, *grid.shape)
    checked = 0
    for k in range(5):
        for box, inst in zip(sample["boxes_ground"][k].numpy(), sample["box_instance"].numpy(), strict=True):
            col, row = grid.to_cell(box[0], box[1])
            r, c = math.floor(row + 0.5), math.floor(col + 0.5)
            if inst == 0 or not (0 <= r < grid.height and 0 <= c < grid.width):
                continue
            # Same id at the box centre in every UAV's map; offsets point from each cell to the centre.
            assert instance[k, present, r, c] == inst
            rr, cc = np.nonzero(instance[k, present] == inst)
            np.testing.assert_allclose(cc + offset[k, 0, rr, cc], col, atol=1e-4)
            np.testing.assert_allclose(rr + offset[k, 1, rr, cc], row, atol=1e-4)
            checked += 1
    assert checked > 10
    np.testing.assert_array_equal(sample["bev"]["semantic"].numpy() > 0, instance[:, present] > 0)
    assert sample["bev"]["centerness"].max() > 0.9


def test_short_range_is_the_central_window_of_the_long_range_maps(sample: dict) -> None:
    config = DataConfig()
    short = config.short_range(sample["bev"]["instance"])
    assert short.shape[-2:] == config.short_grid.shape == (100, 100)
    assert torch.equal(short, sample["bev"]["instance"][..., 50:150, 50:150])


def test_backward_flow_points_to_the_previous_centre(sample: dict) -> None:
    instance = sample["bev"]["instance"].numpy()
    flow = sample["bev"]["flow"].numpy()
    assert np.all(flow[:, 0] == 0)
    moved = 0
    for t in range(1, instance.shape[1]):
        for i in np.unique(instance[0, t])[1:]:
            now, before = np.argwhere(instance[0, t] == i), np.argwhere(instance[0, t - 1] == i)
            if len(before) == 0 or len(now) != len(before):
                continue  # entering/leaving the grid: centroids of clipped footprints are not the centres
            rows, cols = now[:, 0], now[:, 1]
            expected = before.mean(axis=0) - now.mean(axis=0)  # (drow, dcol) of the footprint
            np.testing.assert_allclose(flow[0, t, 1, rows, cols].mean(), expected[0], atol=0.75)
            np.testing.assert_allclose(flow[0, t, 0, rows, cols].mean(), expected[1], atol=0.75)
            moved += np.abs(expected).max() > 1
    assert moved > 0


def test_resizing_scales_intrinsics_and_crops_consistently() -> None:
    full = AirCoDataset(FIXTURE, "val", DataConfig(min_views_visible=0))[0]
    half = AirCoDataset(FIXTURE, "val", DataConfig(image_size=(176, 99), min_views_visible=0))[0]
    square = AirCoDataset(FIXTURE, "val", DataConfig(image_size=(120, 120), min_views_visible=0))[0]
    assert half["images"].shape == (5, 3, 99, 176) and square["images"].shape == (5, 3, 120, 120)
    np.testing.assert_allclose(
        half["intrinsics"][:, :2].numpy(), full["intrinsics"][:, :2].numpy() / 2, rtol=1e-6
    )
    # A pixel of the stored image lands where the cropped K says: u' = s u − left.
    scale = 120 / 198
    left = (round(352 * scale) - 120) // 2
    k_full, k_square = full["intrinsics"][0].numpy(), square["intrinsics"][0].numpy()
    np.testing.assert_allclose(k_square[0, 2], k_full[0, 2] * round(352 * scale) / 352 - left, rtol=1e-5)
    np.testing.assert_allclose(k_square[1, 1], k_full[1, 1] * 120 / 198, rtol=1e-5)


def test_collate_stacks_tensors_and_lists_boxes() -> None:
    dataset = AirCoDataset(FIXTURE, "val")
    batch = collate([dataset[0], dataset[1]])
    assert batch["images"].shape[:2] == (2, 5)
    assert batch["bev"]["flow"].shape[:3] == (2, 5, DataConfig().time_steps)
    assert isinstance(batch["boxes"], list) and len(batch["boxes"]) == 2
    assert batch["boxes"][0].shape[1] == 9 and batch["sample_token"][0] != batch["sample_token"][1]
