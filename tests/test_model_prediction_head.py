"""Prediction head: the temporal input's warp and padding, flow-based ID propagation, losses, an overfit."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from rsdfm.config import HeadConfig, InstanceHeadConfig
from rsdfm.data.targets import backward_flow, instance_maps, segmentation_targets
from rsdfm.data.tracks import instance_tracks
from rsdfm.geometry import BevGrid
from rsdfm.models.heads.prediction import PredictionHead, prediction_targets, temporal_input, warp_to_present
from rsdfm.models.postprocess import Instances, PostProcessor, instances_from_centres, propagate_instances

GRID = BevGrid(-5.0, 5.0, -4.0, 4.0, 1.0)  # 8 rows × 10 columns: swapped axes fail
HEIGHT, WIDTH = GRID.shape


def _shifted(maps: np.ndarray, rows: int, cols: int) -> np.ndarray:
    """``out[..., r, c] = maps[..., r - rows, c - cols]``, zeros where that falls off the map."""
    rolled = np.roll(maps, shift=(rows, cols), axis=(-2, -1))
    if rows > 0:
        rolled[..., :rows, :] = 0
    elif rows < 0:
        rolled[..., rows:, :] = 0
    if cols > 0:
        rolled[..., :, :cols] = 0
    elif cols < 0:
        rolled[..., :, cols:] = 0
    return rolled


def _maps(seed: int, batch: int = 1, channels: int = 3) -> torch.Tensor:
    return torch.randn(batch, channels, HEIGHT, WIDTH, generator=torch.Generator().manual_seed(seed))


def test_a_past_frame_is_warped_by_the_ego_motion_in_whole_cells() -> None:
    past, present = _maps(1, batch=2), _maps(2, batch=2)
    # Item 0: the ego moved by (+2, −1) m, so a ground point at past cell (c, r) is now at (c − 2, r + 1).
    # Item 1: heading +y (yaw π/2) at both keyframes, moved 1 m along its heading: x of its frame.
    past_poses = torch.tensor([[10.0, 20.0, 0.0], [-3.0, 4.0, math.pi / 2]], dtype=torch.float64)
    present_poses = torch.tensor([[12.0, 19.0, 0.0], [-3.0, 5.0, math.pi / 2]], dtype=torch.float64)
    frames = torch.stack([past, present], dim=1)
    warped = warp_to_present(frames, torch.stack([past_poses, present_poses], dim=1), GRID)
    assert warped.shape == (2, 2, 3, HEIGHT, WIDTH)
    expected = [_shifted(past[0].numpy(), 1, -2), _shifted(past[1].numpy(), 0, -1)]
    torch.testing.assert_close(warped[:, 0], torch.from_numpy(np.stack(expected)), atol=1e-5, rtol=0)
    assert torch.equal(warped[:, 1], present)


def test_temporal_input_repeats_the_oldest_frame_when_the_past_is_short() -> None:
    older, present = _maps(3), _maps(4)
    older_pose, present_pose = (0.0, 0.0, 0.0), torch.tensor([1.0, 0.0, 0.0])
    stacked = temporal_input([(older, older_pose), (present, present_pose)], past_frames=2, grid=GRID)
    assert stacked.shape == (1, 3, 3, HEIGHT, WIDTH)
    expected_older = torch.from_numpy(_shifted(older.numpy(), 0, -1))
    torch.testing.assert_close(stacked[:, 0], expected_older, atol=1e-5, rtol=0)
    torch.testing.assert_close(stacked[:, 1], expected_older, atol=1e-5, rtol=0)
    assert torch.equal(stacked[:, 2], present)
    # Only the present: every frame is the present.
    alone = temporal_input([(present, present_pose)], past_frames=2, grid=GRID)
    for t in range(3):
        torch.testing.assert_close(alone[:, t], present, atol=1e-5, rtol=0)


def test_temporal_input_uses_the_last_keyframes_only() -> None:
    frames = [_maps(seed) for seed in range(4)]
    poses = [(float(k), 0.0, 0.0) for k in range(4)]  # one metre (one cell) along x per keyframe
    stacked = temporal_input(list(zip(frames, poses, strict=True)), past_frames=1, grid=GRID)
    assert stacked.shape == (1, 2, 3, HEIGHT, WIDTH)
    torch.testing.assert_close(
        stacked[:, 0], torch.from_numpy(_shifted(frames[2].numpy(), 0, -1)), atol=1e-5, rtol=0
    )
    assert torch.equal(stacked[:, 1], frames[3])


def test_missing_first_frames_repeat_the_oldest_available_one() -> None:
    frames = torch.stack([_maps(5), _maps(6), _maps(7)], dim=1)
    poses = torch.tensor([[[9.0, 9.0, 1.0], [0.0, 0.0, 0.0], [0.0, 2.0, 0.0]]])
    warped = warp_to_present(frames, poses, GRID, valid=torch.tensor([[False, True, True]]))
    expected = torch.from_numpy(_shifted(frames[:, 1].numpy(), -2, 0))
    torch.testing.assert_close(warped[:, 0], expected, atol=1e-5, rtol=0)
    torch.testing.assert_close(warped[:, 1], expected, atol=1e-5, rtol=0)
    for valid in ([[True, False, True]], [[True, True, False]]):
        with pytest.raises(ValueError, match="valid"):
            warp_to_present(frames, poses, GRID, valid=torch.tensor(valid))


def test_ids_move_along_a_constant_flow_and_leave_the_predicted_background() -> None:
    present = np.zeros((HEIGHT, WIDTH), np.int64)
    present[1:3, 1:3] = 3
    present[7, 8] = 5  # on the last row: the first step takes it off the grid
    # Both move by (+1 col, +1 row) per keyframe: the backward flow is (−1, −1); −0.6 and −1.4 round
    # to it, the nearest cell.
    flow = np.zeros((1, 3, 2, HEIGHT, WIDTH), np.float32)
    flow[:, :, 0], flow[:, :, 1] = -0.6, -1.4
    foreground = np.ones((1, 3, HEIGHT, WIDTH), dtype=bool)
    foreground[0, 2, 3, 3] = False
    ids = propagate_instances(present[None], foreground, flow)
    assert ids.shape == (1, 3, HEIGHT, WIDTH) and ids.dtype == np.int64
    step_one = _shifted(present, 1, 1)  # id 5 leaves the grid
    step_two = _shifted(step_one, 1, 1)
    step_two[3, 3] = 0
    assert np.array_equal(ids[0, 0], present)
    assert np.array_equal(ids[0, 1], step_one)
    assert np.array_equal(ids[0, 2], step_two)
    assert (ids[0, 2] == 3).sum() == 3


def test_instance_tracks_are_mean_cells_per_frame() -> None:
    ids = np.zeros((2, 4, 5), dtype=np.int64)
    ids[0, 0, 0] = ids[0, 0, 2] = 2  # id 2: cells (col 0, row 0) and (col 2, row 0) at t = 0, gone at t = 1
    ids[1, 3, 4] = 7
    present, centres = instance_tracks(ids)
    assert present.tolist() == [2, 7]
    assert centres[0, 0].tolist() == [1.0, 0.0] and np.isnan(centres[0, 1]).all()
    assert np.isnan(centres[1, 0]).all() and centres[1, 1].tolist() == [4.0, 3.0]


def _targets() -> dict[str, torch.Tensor]:
    """Past, present and 2 future frames (T = 4) of one instance moving one column per frame."""
    instance = torch.zeros(1, 4, HEIGHT, WIDTH, dtype=torch.int64)
    flow = torch.zeros(1, 4, 2, HEIGHT, WIDTH)
    for t in range(4):
        instance[0, t, 3:5, 2 + t : 4 + t] = 1
        if t > 0:
            flow[0, t, 0, 3:5, 2 + t : 4 + t] = -1.0
    valid = torch.tensor([[True, True, True, False]])  # the last future frame is past the scene's end
    return prediction_targets(instance, flow, valid, past_frames=1)


def test_targets_are_the_present_and_future_frames() -> None:
    targets = _targets()
    assert targets["segmentation"].shape == (1, 3, HEIGHT, WIDTH)
    assert targets["flow"].shape == (1, 3, 2, HEIGHT, WIDTH)
    assert targets["valid"].tolist() == [[True, True, False]]
    assert targets["segmentation"][0, 0, 3:5, 3:5].eq(1).all() and targets["segmentation"][0, 0].sum() == 4


def test_loss_is_minimal_when_perfect_and_ignores_background_and_invalid_frames() -> None:
    targets = _targets()
    head = PredictionHead(3, past_frames=1, future_frames=2)
    perfect = {
        "segmentation": torch.nn.functional.one_hot(targets["segmentation"], 2).permute(0, 1, 4, 2, 3).float()
        * 40,
        "flow": targets["flow"].clone(),
    }
    perfect["flow"][0, :2, :, 0, 0] = 9.0  # background: must not count
    perfect["flow"][0, 2] = 9.0  # an invalid frame: must not count
    perfect["segmentation"][0, 2] *= -1
    assert head.loss(perfect, targets)["total"].item() == pytest.approx(0.0, abs=1e-6)
    wrong = {**perfect, "flow": perfect["flow"].clone()}
    wrong["flow"][0, 1, 0, 3, 4] += 0.5  # smooth L1: 0.5 · 0.5² on a foreground cell of frame 1 (of 8 cells)
    expected = 0.2 * 0.5 * 0.5**2 * 0.95 / 8
    assert head.loss(wrong, targets)["flow"].item() == pytest.approx(expected, rel=1e-5)
    flipped = {**perfect, "segmentation": -perfect["segmentation"]}
    assert head.loss(flipped, targets)["segmentation"].item() > 1.0


def test_the_flow_loss_ignores_cells_whose_target_is_unknown() -> None:
    """A NaN flow target (an instance new at that frame) counts for nothing, whatever is predicted there."""
    targets = _targets()
    head = PredictionHead(3, past_frames=1, future_frames=2)
    outputs = {"segmentation": torch.zeros(1, 3, 2, HEIGHT, WIDTH), "flow": targets["flow"].clone()}
    outputs["flow"][0, 0, 0, 3, 3] += 1.0  # present frame, cell (col 3, row 3): off by 1 in x
    outputs["flow"][0, 1, 0, 3, 5] += 7.0  # frame 1, cell (col 5, row 3): its target becomes unknown
    unknown = {**targets, "flow": targets["flow"].clone()}
    unknown["flow"][0, 1, :, 3, 5] = float("nan")
    # The one counted error: smooth L1 of 1 is 0.5, on frame 0 (discount 1), over 4 + 3 counted cells.
    expected = 0.2 * 0.5 / 7
    assert head.loss(outputs, unknown)["flow"].item() == pytest.approx(expected, rel=1e-5)


def test_head_shapes_decode_and_a_few_steps_lower_the_loss() -> None:
    torch.manual_seed(0)
    targets = _targets()
    head = PredictionHead(3, past_frames=1, future_frames=2, hidden=4, depth=1)
    frames = torch.randn(1, 2, 3, HEIGHT, WIDTH)
    outputs = head(frames)
    assert outputs["segmentation"].shape == (1, 3, 2, HEIGHT, WIDTH)
    assert outputs["flow"].shape == (1, 3, 2, HEIGHT, WIDTH)
    present = targets["instance"][0, 0].numpy()
    postprocessor = PostProcessor(GRID, HeadConfig(), InstanceHeadConfig(), predicts=True)
    decoded = {f"pred.{name}": maps.detach().numpy() for name, maps in outputs.items()}
    ids = postprocessor.future_instances(
        decoded, [Instances(present, np.zeros(0, np.int64), np.zeros((0, 2), np.int64))]
    )
    assert ids.shape == (1, 3, HEIGHT, WIDTH) and np.array_equal(ids[0, 0], present)
    with pytest.raises(ValueError, match="frames"):
        head(torch.randn(1, 3, 3, HEIGHT, WIDTH))
    optimiser = torch.optim.Adam(head.parameters(), lr=1e-2)
    first = None
    for _ in range(15):
        loss = head.loss(head(frames), targets)["total"]
        first = loss.item() if first is None else first
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
    assert head.loss(head(frames), targets)["total"].item() < 0.5 * first


def test_the_loaders_targets_decode_and_propagate_back_into_its_instances() -> None:
    # Three vehicles (one rotated) 2 m per keyframe along x, on a 1 m grid: whole cells per step, so
    # the targets' own centerness, offset and flow must give back their instance maps exactly.
    grid = BevGrid(-12.0, 12.0, -8.0, 8.0, 1.0)
    start = np.array([[-8.5, -4.5, 0.0], [-6.5, 3.5, 0.6], [2.5, -0.5, math.pi / 2]])  # x, y, yaw
    frames = []
    for t in range(4):  # one past, the present, two future keyframes
        boxes = np.zeros((3, 9))
        boxes[:, 0], boxes[:, 1], boxes[:, 6] = start[:, 0] + 2.0 * t, start[:, 1], start[:, 2]
        boxes[:, 3:6] = (2.0, 4.0, 1.5)  # w, l, h
        frames.append((np.array([1, 2, 3]), boxes))
    instance, centres = instance_maps(grid, frames, num_ids=4)
    present_maps = segmentation_targets(
        grid, instance[1], centres[1], frames[1][0], 2.0, np.array([0, 1, 1, 1])
    )
    targets = {
        key: torch.from_numpy(value)
        for key, value in {
            **present_maps,
            "instance": instance,
            "flow": backward_flow(instance, centres),
        }.items()
    }
    present = instances_from_centres(
        targets["centerness"][0].numpy(), targets["offset"].numpy(), targets["semantic"].numpy(), 0.1, 3, 10
    )
    truth = targets["instance"][1:].numpy()  # present and future
    on = truth[0] > 0
    relabel = dict(zip(present.ids[on].tolist(), truth[0][on].tolist(), strict=True))
    assert sorted(relabel) == [1, 2, 3] and sorted(relabel.values()) == [1, 2, 3]
    assert np.array_equal(present.ids > 0, on)
    flow = targets["flow"][1:][None].numpy().astype(np.float32)
    ids = propagate_instances(present.ids[None], (truth > 0)[None], flow)[0]
    assert np.array_equal(np.vectorize(lambda k: relabel.get(int(k), 0))(ids), truth)
