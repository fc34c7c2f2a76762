"""BEV targets, the typed sample per task set, ground-frame boxes, image resizing and batching."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from conftest import TINY_DATA
from rsdfm.config import load_config
from rsdfm.data import (
    TASKS,
    AirCoDataset,
    DataConfig,
    GridConfig,
    Sample,
    boxes_in_ground_frame,
    collate,
    make_dataset,
)
from rsdfm.data.targets import backward_flow, rasterise_boxes
from rsdfm.errors import InputError, UsageError
from rsdfm.geometry import BevGrid, box_corners_xy, world_to_ground_points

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
def sample() -> Sample:
    dataset = AirCoDataset(TINY_DATA, "train", tasks=TASKS)
    return dataset[len(dataset) // 2]


def test_targets_agree_with_boxes_in_every_uav_frame(sample: Sample) -> None:
    config, grid = DataConfig(), GridConfig().long_grid
    present = config.past_frames
    assert sample.segmentation is not None and sample.prediction is not None
    instance = sample.prediction.instance.numpy()
    offset = sample.segmentation.offset.numpy()
    assert instance.shape == (5, config.time_steps, *grid.shape)
    np.testing.assert_array_equal(sample.segmentation.instance.numpy(), instance[:, present])
    checked = 0
    for k in range(5):
        boxes = boxes_in_ground_frame(sample.boxes.double().numpy(), sample.ground_pose[k].double().numpy())
        for box, inst in zip(boxes, sample.box_instance.numpy(), strict=True):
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
    np.testing.assert_array_equal(sample.segmentation.semantic.numpy() > 0, instance[:, present] > 0)
    assert sample.segmentation.centerness.max() > 0.9


def test_short_range_is_the_central_window_of_the_long_range_maps(sample: Sample) -> None:
    grid = GridConfig()
    assert sample.segmentation is not None
    short = grid.short_range(sample.segmentation.instance)
    assert short.shape[-2:] == grid.short_grid.shape == (100, 100)
    assert torch.equal(short, sample.segmentation.instance[..., 50:150, 50:150])


def test_backward_flow_points_to_the_previous_centre(sample: Sample) -> None:
    assert sample.prediction is not None
    instance = sample.prediction.instance.numpy()
    flow = sample.prediction.flow.numpy()
    # At the window's first step every instance is new: its motion is unknown; off instances it is 0.
    first_on = np.broadcast_to((instance[:, 0] > 0)[:, None], flow[:, 0].shape)
    assert first_on.any() and np.isnan(flow[:, 0][first_on]).all() and np.all(flow[:, 0][~first_on] == 0)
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


def test_backward_flow_is_unknown_on_an_instance_new_at_t() -> None:
    """Id 1 moves from cell (col 1, row 1) to (2, 1); id 2 appears at t = 1 on (0, 3): FIERY ignores the
    flow of an instance without a previous position instead of calling it a zero motion."""
    instance = np.zeros((2, 4, 4), np.int64)
    instance[0, 1, 1] = instance[1, 1, 2] = 1
    instance[1, 3, 0] = 2
    centres = np.full((2, 3, 2), np.nan, np.float32)
    centres[0, 1], centres[1, 1], centres[1, 2] = (1.0, 1.0), (2.0, 1.0), (0.0, 3.0)
    flow = backward_flow(instance, centres)
    assert np.isnan(flow[0, :, 1, 1]).all() and np.isnan(flow[1, :, 3, 0]).all()
    assert flow[1, :, 1, 2].tolist() == [-1.0, 0.0]  # back to (1, 1): one column left
    known = ~np.isnan(flow)
    assert known.sum() == 2 * (2 * 16 - 2) and np.count_nonzero(flow[known]) == 1


def test_a_window_past_the_scenes_ends_is_marked_invalid_and_empty() -> None:
    dataset = AirCoDataset(TINY_DATA, "val", tasks=("det", "pred"))
    last_of_first_scene = max(k for k, (s, _) in enumerate(dataset.index) if s == 0)
    for index, valid in (
        (0, [False, False, True, True, True, True, True]),
        (last_of_first_scene, [True, True, True, False, False, False, False]),
    ):
        prediction = dataset[index].prediction
        assert prediction is not None and prediction.time_valid.dtype == torch.bool
        assert prediction.time_valid.tolist() == valid
        invalid = ~prediction.time_valid
        assert not prediction.instance[:, invalid].any() and not prediction.flow[:, invalid].any()
        assert prediction.instance[:, ~invalid].any()


@pytest.mark.parametrize("tasks", [("det",), ("det", "seg"), ("det", "pred"), ("det", "seg", "pred")])
def test_a_sample_holds_the_targets_of_its_tasks_only(tasks: tuple[str, ...]) -> None:
    config = DataConfig()
    grid = GridConfig(half_extent=30.0, resolution=2.0, short_half_extent=15.0)  # 30 × 30
    sample = AirCoDataset(TINY_DATA, "val", config, grid=grid, image_size=(64, 36), tasks=tasks)[3]
    n, m = 5, len(sample.boxes)
    expected_camera = {
        "images": ((n, 3, 36, 64), torch.float32),
        "intrinsics": ((n, 3, 3), torch.float32),
        "cam_to_world": ((n, 4, 4), torch.float32),
        "ground_pose": ((n, 3), torch.float32),
        "altitude": ((n,), torch.float32),
        "boxes": ((m, 9), torch.float32),
        "labels": ((m,), torch.int64),
        "num_views_visible": ((m,), torch.int64),
    }
    for name, (shape, dtype) in expected_camera.items():
        value = getattr(sample, name)
        assert (tuple(value.shape), value.dtype) == (shape, dtype), name
    assert m > 0 and isinstance(sample.sample_token, str) and isinstance(sample.timestamp_us, int)
    if "seg" in tasks:
        seg = sample.segmentation
        assert seg is not None
        assert (tuple(seg.instance.shape), seg.instance.dtype) == ((n, 30, 30), torch.int64)
        assert (tuple(seg.semantic.shape), seg.semantic.dtype) == ((n, 30, 30), torch.int64)
        assert (tuple(seg.centerness.shape), seg.centerness.dtype) == ((n, 1, 30, 30), torch.float32)
        assert (tuple(seg.offset.shape), seg.offset.dtype) == ((n, 2, 30, 30), torch.float32)
        assert seg.instance.any()
    else:
        assert sample.segmentation is None
    if "pred" in tasks:
        pred = sample.prediction
        t = config.time_steps
        assert pred is not None
        assert (tuple(pred.instance.shape), pred.instance.dtype) == ((n, t, 30, 30), torch.int64)
        assert (tuple(pred.flow.shape), pred.flow.dtype) == ((n, t, 2, 30, 30), torch.float32)
        assert tuple(pred.time_valid.shape) == (t,)
    else:
        assert sample.prediction is None
    if tasks == ("det",):
        assert sample.box_instance is None
    else:
        assert (tuple(sample.box_instance.shape), sample.box_instance.dtype) == ((m,), torch.int64)


def test_segmentation_targets_do_not_depend_on_prediction_being_on() -> None:
    """Segmentation alone rasterises the present frame only; its maps are those of the full window's
    present step (instance ids may be numbered differently: they are sample-local)."""
    alone = AirCoDataset(TINY_DATA, "val", tasks=("det", "seg"))[4]
    both = AirCoDataset(TINY_DATA, "val", tasks=("det", "seg", "pred"))[4]
    assert alone.segmentation is not None and both.segmentation is not None
    for name in ("semantic", "centerness", "offset"):
        assert torch.equal(getattr(alone.segmentation, name), getattr(both.segmentation, name)), name
    a, b = alone.segmentation.instance, both.segmentation.instance
    assert torch.equal(a > 0, b > 0)
    pairs = set(zip(a.flatten().tolist(), b.flatten().tolist(), strict=True))
    assert len(pairs) == len(set(a.flatten().tolist())) == len(set(b.flatten().tolist()))  # a relabelling
    assert torch.equal(alone.box_instance > 0, both.box_instance > 0)


def test_unknown_tasks_are_rejected() -> None:
    with pytest.raises(UsageError, match="unknown task 'segm'"):
        AirCoDataset(TINY_DATA, "val", tasks=("det", "segm"))  # type: ignore[arg-type]


def test_make_dataset_follows_the_run_config() -> None:
    config = load_config("tiny", overrides=("model.tasks=[det, seg]",))
    dataset = make_dataset(config, TINY_DATA, "val")
    sample = dataset[0]
    assert sample.images.shape[-2:] == (64, 112)  # the encoder's image size
    assert sample.segmentation is not None and sample.segmentation.instance.shape[-2:] == (30, 30)
    assert sample.prediction is None
    with pytest.raises(InputError, match="does not exist"):
        make_dataset(config, TINY_DATA / "nowhere", "val")


def test_resizing_scales_intrinsics_and_crops_consistently() -> None:
    config = DataConfig(min_views_visible=0)
    full = AirCoDataset(TINY_DATA, "val", config)[0]
    half = AirCoDataset(TINY_DATA, "val", config, image_size=(176, 99))[0]
    square = AirCoDataset(TINY_DATA, "val", config, image_size=(120, 120))[0]
    assert half.images.shape == (5, 3, 99, 176) and square.images.shape == (5, 3, 120, 120)
    np.testing.assert_allclose(half.intrinsics[:, :2].numpy(), full.intrinsics[:, :2].numpy() / 2, rtol=1e-6)
    # A pixel of the stored image lands where the cropped K says: u' = s u − left.
    scale = 120 / 198
    left = (round(352 * scale) - 120) // 2
    k_full, k_square = full.intrinsics[0].numpy(), square.intrinsics[0].numpy()
    np.testing.assert_allclose(k_square[0, 2], k_full[0, 2] * round(352 * scale) / 352 - left, rtol=1e-5)
    np.testing.assert_allclose(k_square[1, 1], k_full[1, 1] * 120 / 198, rtol=1e-5)


def test_collate_stacks_tensors_and_targets_and_lists_boxes() -> None:
    dataset = AirCoDataset(TINY_DATA, "val", tasks=TASKS)
    first, second = dataset[0], dataset[1]
    batch = collate([first, second])
    assert batch.images.shape[:2] == (2, 5) and torch.equal(batch.images[1], second.images)
    assert batch.ground_pose.shape == (2, 5, 3)
    assert batch.segmentation is not None and batch.prediction is not None
    assert batch.segmentation.offset.shape == (2, 5, 2, 200, 200)
    assert torch.equal(batch.segmentation.semantic[1], second.segmentation.semantic)
    assert batch.prediction.flow.shape[:3] == (2, 5, DataConfig().time_steps)
    assert batch.prediction.time_valid.shape == (2, DataConfig().time_steps)
    assert isinstance(batch.boxes, list) and len(batch.boxes) == 2
    assert torch.equal(batch.boxes[1], second.boxes)
    assert torch.equal(batch.box_instance[0], first.box_instance)
    assert batch.sample_token == [first.sample_token, second.sample_token]
    assert batch.timestamp_us == [first.timestamp_us, second.timestamp_us]
    detection_only = collate([AirCoDataset(TINY_DATA, "val")[0]])
    assert detection_only.segmentation is None and detection_only.prediction is None
    assert detection_only.box_instance is None and detection_only.images.shape[0] == 1
