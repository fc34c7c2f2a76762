"""Detection head: targets, losses and max-pool NMS decoding on hand-built maps."""

from __future__ import annotations

import math

import pytest
import torch

from rsdfm.config import HeadConfig
from rsdfm.geometry import BevGrid
from rsdfm.models.heads.detection import (
    REGRESSION_HEADS,
    build_targets,
    decode_detections,
    detection_loss,
    draw_gaussian,
    gaussian_focal_loss,
    gaussian_radius,
)

GRID = BevGrid.square(20.0, 1.0)  # 40 × 40 cells, cell (c, r) centred at x = -19.5 + c, y = -19.5 + r
CONFIG = HeadConfig(score_threshold=0.3, max_detections=50)


def _empty_outputs(num_classes: int = 3) -> dict[str, torch.Tensor]:
    shape = GRID.shape
    outputs = {"heatmap": torch.full((1, num_classes, *shape), -10.0)}
    outputs.update({name: torch.zeros(1, size, *shape) for name, size in REGRESSION_HEADS.items()})
    outputs["rot"][:, 1] = 1.0  # cos = 1: yaw 0
    return outputs


def test_decode_returns_the_built_peaks_with_their_regressions() -> None:
    outputs = _empty_outputs()
    # A vehicle peak at cell (col 25, row 10) with a neighbour of lower score (suppressed by NMS).
    outputs["heatmap"][0, 0, 10, 25] = 3.0
    outputs["heatmap"][0, 0, 10, 26] = 2.0
    outputs["offset"][0, :, 10, 25] = torch.tensor([0.25, -0.5])
    outputs["z"][0, 0, 10, 25] = 0.8
    outputs["size"][0, :, 10, 25] = torch.log(torch.tensor([1.8, 4.5, 1.5]))
    outputs["rot"][0, :, 10, 25] = torch.tensor([math.sin(0.7), math.cos(0.7)])
    # A pedestrian below the score threshold: dropped.
    outputs["heatmap"][0, 2, 30, 5] = -1.0
    (result,) = decode_detections(outputs, GRID, CONFIG)
    assert result["labels"].tolist() == [0]
    assert result["scores"][0] == pytest.approx(torch.sigmoid(torch.tensor(3.0)).item())
    x, y, z, w, length, h, yaw, vx, vy = result["boxes"][0].tolist()
    assert (x, y) == pytest.approx((-19.5 + 25.25, -19.5 + 9.5))
    assert (z, w, length, h, yaw, vx, vy) == pytest.approx((0.8, 1.8, 4.5, 1.5, 0.7, 0.0, 0.0), abs=1e-5)


def test_targets_decode_back_to_the_boxes() -> None:
    boxes = torch.tensor(
        [[3.3, -7.6, 0.9, 1.9, 4.6, 1.6, 2.5, 0.0, 0.0], [-12.2, 15.1, 0.9, 0.6, 0.6, 1.8, -1.0, 0.0, 0.0]]
    )
    labels = torch.tensor([0, 2])
    targets = build_targets([boxes], [labels], GRID, 3, CONFIG)
    assert targets["mask"].tolist() == [[1.0, 1.0]]
    assert targets["heatmap"].max() == 1.0 and int((targets["heatmap"] == 1).sum()) == 2
    outputs = _empty_outputs()
    # Logits that put the gaussians' peaks above the threshold and everything else below.
    outputs["heatmap"] = torch.where(targets["heatmap"] == 1, 5.0, -5.0)
    regression = targets["regression"][0]  # [M, 8] in REGRESSION_HEADS order
    flat = torch.cat([outputs[n] for n in REGRESSION_HEADS], dim=1).flatten(2)
    flat[0, :, targets["index"][0]] = regression.T
    start = 0
    for name, size in REGRESSION_HEADS.items():
        outputs[name] = flat[:, start : start + size].view(1, size, *GRID.shape)
        start += size
    (result,) = decode_detections(outputs, GRID, CONFIG)
    order = torch.argsort(result["labels"])
    assert result["labels"][order].tolist() == [0, 2]
    torch.testing.assert_close(result["boxes"][order], boxes, atol=1e-5, rtol=0)


def test_gaussian_is_one_at_the_centre_and_clipped_at_the_border() -> None:
    heat = torch.zeros(5, 5)
    draw_gaussian(heat, 0, 4, 2)
    assert heat[4, 0] == 1.0 and 0 < heat[3, 1] < 1 and heat[0, 4] == 0
    assert gaussian_radius(4.0, 2.0, 0.1) > 0


def test_focal_loss_prefers_the_right_heatmap() -> None:
    target = torch.zeros(1, 1, 9, 9)
    draw_gaussian(target[0, 0], 4, 4, 2)
    right = torch.where(target == 1, 6.0, -6.0)
    wrong = torch.where(target == 1, -6.0, 6.0)
    assert gaussian_focal_loss(right, target) < 0.01 < gaussian_focal_loss(wrong, target)


def test_loss_is_zero_regression_for_exact_predictions() -> None:
    boxes = torch.tensor([[1.2, 2.3, 0.5, 2.0, 4.0, 1.5, 0.3, 0.0, 0.0]])
    targets = build_targets([boxes], [torch.tensor([0])], GRID, 3, CONFIG)
    outputs = _empty_outputs()
    cell = int(targets["index"][0, 0])
    row, col = divmod(cell, GRID.width)
    values = targets["regression"][0, 0]
    start = 0
    for name, size in REGRESSION_HEADS.items():
        outputs[name][0, :, row, col] = values[start : start + size]
        start += size
    losses = detection_loss(outputs, targets, CONFIG)
    assert losses["regression"].item() == pytest.approx(0.0, abs=1e-6)
    assert losses["total"] >= losses["heatmap"]
