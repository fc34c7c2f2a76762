"""Instance segmentation head and its decoding (the post-processor's centre NMS and grouping by offset),
losses and an overfit, on hand-built maps."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from rsdfm.config import HeadConfig, InstanceHeadConfig
from rsdfm.geometry import BevGrid
from rsdfm.models.heads.segmentation import InstanceHead, regression_loss, segmentation_loss
from rsdfm.models.postprocess import Instances, PostProcessor, find_instance_centres, instances_from_centres

HEIGHT, WIDTH = 8, 10


def decode_instances(head_outputs: dict[str, torch.Tensor]) -> list[Instances]:
    """The post-processor's instances of the instance head's outputs (FIERY's decoding settings)."""
    postprocessor = PostProcessor(BevGrid(0, WIDTH, 0, HEIGHT, 1.0), HeadConfig(), InstanceHeadConfig())
    outputs = {f"seg.{name}": maps.detach().numpy() for name, maps in head_outputs.items()}
    return postprocessor.decode_instances(outputs, postprocessor.semantic(outputs))


def _two_instances() -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Centerness, offset and class maps of two touching instances and the instance map they must give.

    Instance A (class 1) centred at cell (col 2, row 3), instance B (class 2) at (col 6, row 3). Every
    foreground cell points exactly at its own centre, except cell (col 4, row 3): it lies 2 cells from
    both centres, but its offset (+1.5, 0) points at (5.5, 3), nearer to B.
    """
    centerness = torch.zeros(HEIGHT, WIDTH)
    centerness[3, 2], centerness[3, 6] = 0.9, 0.8
    centerness[3, 3] = 0.7  # next to A's peak: suppressed by the NMS
    classes = torch.zeros(HEIGHT, WIDTH, dtype=torch.int64)
    classes[2:5, 1:4] = 1
    classes[2:5, 5:8] = 2
    classes[3, 4] = 1  # the contested cell, predicted class 1
    offset = torch.zeros(2, HEIGHT, WIDTH)
    for row in range(2, 5):
        for col in range(1, 8):
            centre_col = 2 if col < 4 else 6
            offset[0, row, col] = centre_col - col
            offset[1, row, col] = 3 - row
    offset[:, 3, 4] = torch.tensor([1.5, 0.0])
    offset[:, 0, 0] = torch.tensor([6.0, 3.0])  # a background cell: never grouped, whatever its offset
    expected = torch.zeros(HEIGHT, WIDTH, dtype=torch.int64)
    expected[2:5, 1:4] = 1
    expected[2:5, 5:8] = 2
    expected[3, 4] = 2
    return centerness, offset, classes, expected


def test_centres_are_local_maxima_above_the_threshold_strongest_first() -> None:
    heat = torch.zeros(7, 7)
    heat[1, 1] = 0.5  # a maximum
    heat[1, 2] = 0.4  # its neighbour: not a maximum
    heat[5, 5] = 0.9  # the strongest maximum
    heat[5, 1] = 0.05  # a maximum below the threshold
    heat[3, 4] = 0.3  # a maximum: its 3×3 window holds nothing larger
    heat = heat.numpy()
    centres = find_instance_centres(heat, threshold=0.1, nms_kernel=3, max_instances=10)
    assert centres.tolist() == [[5, 5], [1, 1], [4, 3]]  # (col, row), by score
    assert find_instance_centres(heat, 0.1, 3, max_instances=2).tolist() == [[5, 5], [1, 1]]
    # A 5×5 window reaches (5, 5) from (4, 3): that one is suppressed too.
    assert find_instance_centres(heat, 0.1, 5, max_instances=10).tolist() == [[5, 5], [1, 1]]


def test_crafted_maps_give_the_expected_instance_map() -> None:
    centerness, offset, classes, expected = _two_instances()
    instances = instances_from_centres(centerness.numpy(), offset.numpy(), classes.numpy(), 0.1, 3, 100)
    np.testing.assert_array_equal(instances.ids, expected.numpy())
    # B holds 9 cells of class 2 and the contested cell of class 1: the majority is class 2.
    assert instances.classes.tolist() == [1, 2]
    assert instances.centres.tolist() == [[2.0, 3.0], [6.0, 3.0]]


def test_centres_without_foreground_are_dropped_and_ids_renumbered() -> None:
    centerness, offset, classes, expected = _two_instances()
    centerness[7, 9] = 0.95  # the strongest centre, but no foreground cell goes to it
    instances = instances_from_centres(centerness.numpy(), offset.numpy(), classes.numpy(), 0.1, 3, 100)
    np.testing.assert_array_equal(instances.ids, expected.numpy())
    background = instances_from_centres(
        centerness.numpy(), offset.numpy(), np.zeros((HEIGHT, WIDTH), np.int64), 0.1, 3, 100
    )
    assert not background.ids.any() and background.classes.size == 0


def test_the_post_processor_reads_the_head_outputs() -> None:
    centerness, offset, classes, expected = _two_instances()
    logits = torch.nn.functional.one_hot(classes, 3).permute(2, 0, 1).float()[None] * 10
    outputs = {"segmentation": logits, "centerness": centerness[None, None], "offset": offset[None]}
    (instances,) = decode_instances(outputs)
    np.testing.assert_array_equal(instances.ids, expected.numpy())


def test_top_k_cross_entropy_matches_a_hand_computation() -> None:
    # One frame of 4 cells, 2 classes; logits (0, z) so p(class 1) = sigmoid(z).
    z = torch.tensor([2.0, -1.0, 0.5, 3.0])
    target = torch.tensor([1, 1, 0, 0])
    logits = torch.stack([torch.zeros(4), z]).view(1, 1, 2, 2, 2)
    weights = torch.tensor([1.0, 2.0])
    cells = [
        2.0 * math.log(1 + math.exp(-2.0)),
        2.0 * math.log(1 + math.exp(1.0)),
        math.log(1 + math.exp(0.5)),
        math.log(1 + math.exp(3.0)),
    ]
    hardest = sorted(cells, reverse=True)
    loss = segmentation_loss(logits, target.view(1, 1, 2, 2), weights, top_k_ratio=0.5)
    assert loss.item() == pytest.approx((hardest[0] + hardest[1]) / 2, rel=1e-6)
    everything = segmentation_loss(logits, target.view(1, 1, 2, 2), weights, top_k_ratio=1.0)
    assert everything.item() == pytest.approx(sum(cells) / 4, rel=1e-6)


def test_regression_loss_counts_masked_cells_and_valid_frames_only() -> None:
    target = torch.zeros(1, 2, 2, 1, 3)
    prediction = target.clone()
    prediction[0, 0, :, 0, 0] = torch.tensor([1.0, -2.0])  # 3 off on a counted cell
    prediction[0, 0, :, 0, 2] = 5.0  # off on a masked-out cell
    prediction[0, 1] = 7.0  # off everywhere on an invalid frame
    mask = torch.tensor([[[[True, True, False]], [[True, True, True]]]])
    valid = torch.tensor([[True, False]])
    assert regression_loss(prediction, target, "l1", mask, valid=valid).item() == pytest.approx(3.0 / 2)
    assert regression_loss(prediction, target, "l2", mask, valid=valid).item() == pytest.approx(5.0 / 2)
    # Smooth L1 (β = 1): 0.5 for the 1 off, 1.5 for the 2 off.
    assert regression_loss(prediction, target, "smooth_l1", mask, valid=valid).item() == pytest.approx(
        2.0 / 2
    )
    # The second frame counted, discounted by 0.5: its 3 cells are 14 off each.
    both = regression_loss(prediction, target, "l1", mask, discount=0.5)
    assert both.item() == pytest.approx((3.0 + 3 * 14 * 0.5) / 5)
    assert regression_loss(prediction, target, "l1", torch.zeros_like(mask)).item() == 0.0


def _targets() -> dict[str, torch.Tensor]:
    centerness, offset, classes, _ = _two_instances()
    semantic = (classes > 0).long()
    return {
        "semantic": semantic[None],
        "centerness": centerness[None, None],
        "offset": offset[None] * semantic,
    }


def test_loss_is_minimal_for_a_perfect_prediction_and_ignores_background_offsets() -> None:
    targets = _targets()
    head = InstanceHead(4, num_classes=1)
    perfect = {
        "segmentation": torch.nn.functional.one_hot(targets["semantic"], 2).permute(0, 3, 1, 2).float() * 40,
        "centerness": targets["centerness"].clone(),
        "offset": targets["offset"].clone(),
    }
    perfect["offset"][0, :, 0, 0] = torch.tensor([9.0, -9.0])  # background: must not count
    losses = head.loss(perfect, targets)
    assert losses["total"].item() == pytest.approx(0.0, abs=1e-6)
    wrong_offset = {**perfect, "offset": perfect["offset"].clone()}
    wrong_offset["offset"][0, 0, 3, 2] += 2.0  # a foreground cell 2 cells off, among 19 foreground cells
    assert head.loss(wrong_offset, targets)["offset"].item() == pytest.approx(0.2 * 2.0 / 19, rel=1e-5)
    wrong_centre = {**perfect, "centerness": torch.zeros_like(perfect["centerness"])}
    expected_l2 = float((targets["centerness"] ** 2).mean())
    assert head.loss(wrong_centre, targets)["centerness"].item() == pytest.approx(
        10.0 * expected_l2, rel=1e-5
    )
    flipped = {**perfect, "segmentation": -perfect["segmentation"]}
    assert head.loss(flipped, targets)["segmentation"].item() > 1.0


def test_outputs_have_the_documented_shapes_and_a_few_steps_lower_the_loss() -> None:
    torch.manual_seed(0)
    targets = _targets()
    head = InstanceHead(4, num_classes=1, hidden=8)
    features = torch.randn(1, 4, HEIGHT, WIDTH)
    outputs = head(features)
    assert outputs["segmentation"].shape == (1, 2, HEIGHT, WIDTH)
    assert outputs["centerness"].shape == (1, 1, HEIGHT, WIDTH)
    assert outputs["offset"].shape == (1, 2, HEIGHT, WIDTH)
    assert outputs["centerness"].min() >= 0 and outputs["centerness"].max() <= 1
    (instances,) = decode_instances(outputs)
    assert instances.ids.dtype == np.int64 and instances.ids.shape == (HEIGHT, WIDTH)
    optimiser = torch.optim.Adam(head.parameters(), lr=1e-2)
    first = None
    for _ in range(15):
        loss = head.loss(head(features), targets)["total"]
        first = loss.item() if first is None else first
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
    assert head.loss(head(features), targets)["total"].item() < 0.5 * first


def test_bad_arguments_are_refused() -> None:
    with pytest.raises(ValueError, match="class_weights"):
        InstanceHead(4, num_classes=2, class_weights=(1.0, 2.0))
    with pytest.raises(ValueError, match="top_k_ratio"):
        InstanceHead(4, top_k_ratio=0.0)
