"""Detection head: targets, losses, and the post-processor's max-pool NMS decoding on hand-built maps."""

from __future__ import annotations

import math

import pytest
import torch

from rsdfm.config import HeadConfig
from rsdfm.geometry import BevGrid
from rsdfm.models.heads.detection import (
    build_targets,
    detection_loss,
    draw_gaussian,
    gaussian_focal_loss,
    gaussian_radius,
)
from rsdfm.models.postprocess import REGRESSION_HEADS, Detections, PostProcessor, torch_kernels

GRID = BevGrid.square(20.0, 1.0)  # 40 × 40 cells, cell (c, r) centred at x = -19.5 + c, y = -19.5 + r
CONFIG = HeadConfig(score_threshold=0.3, max_detections=50)


def decode(outputs: dict[str, torch.Tensor]) -> list[Detections]:
    """The post-processor's detections of head outputs, with torch's functions (as a torch model's)."""
    postprocessor = PostProcessor(GRID, CONFIG, kernels=torch_kernels())
    return postprocessor.detections({name: maps.numpy() for name, maps in outputs.items()})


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
    (result,) = decode(outputs)
    assert result.labels.tolist() == [0]
    assert result.scores[0] == torch.sigmoid(torch.tensor(3.0)).item()  # torch's sigmoid, exactly
    x, y, z, w, length, h, yaw, vx, vy = result.boxes[0].tolist()
    assert (x, y) == pytest.approx((-19.5 + 25.25, -19.5 + 9.5))
    assert (z, w, length, h, yaw, vx, vy) == pytest.approx((0.8, 1.8, 4.5, 1.5, 0.7, 0.0, 0.0), abs=1e-5)


def test_targets_decode_back_to_the_boxes() -> None:
    boxes = torch.tensor(
        [[3.3, -7.6, 0.9, 1.9, 4.6, 1.6, 2.5, 0.0, 0.0], [-12.2, 15.1, 0.9, 0.6, 0.6, 1.8, -1.0, 0.0, 0.0]]
    )
    labels = torch.tensor([0, 2])
    targets = build_targets([boxes], [labels], GRID, 3, CONFIG)
    assert targets["mask"].tolist() == [[1.0, 1.0]]
    # (3.3, -7.6) is 22.8 columns and 11.9 rows from the first cell's centre: cell (col 23, row 12), offset
    # (-0.2, -0.1); (-12.2, 15.1) is at 7.3 and 34.6: cell (7, 35), offset (0.3, -0.4).
    assert targets["index"].tolist() == [[12 * 40 + 23, 35 * 40 + 7]]
    torch.testing.assert_close(targets["regression"][0, :, :2], torch.tensor([[-0.2, -0.1], [0.3, -0.4]]))
    assert targets["heatmap"][0, 0, 12, 23] == 1.0 and targets["heatmap"][0, 2, 35, 7] == 1.0
    assert int((targets["heatmap"] == 1).sum()) == 2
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
    (result,) = decode(outputs)
    order = result.labels.argsort()
    assert result.labels[order].tolist() == [0, 2]
    torch.testing.assert_close(torch.from_numpy(result.boxes[order]).float(), boxes, atol=1e-5, rtol=0)


def test_gaussian_is_one_at_the_centre_and_clipped_at_the_border() -> None:
    heat = torch.zeros(5, 5)
    heat[0, 0] = 0.5  # outside the kernel: kept
    heat[4, 1] = 2.0  # above the kernel: the maximum is kept
    draw_gaussian(heat, 0, 4, 2)  # col 0, row 4: the bottom-left corner, radius 2
    # σ = (2·2 + 1)/6 = 5/6, so a cell (dr, dc) away holds exp(-(dr² + dc²) · 18/25), within |dr|, |dc| ≤ 2.
    expected = torch.zeros(5, 5)
    for row in range(2, 5):
        for col in range(3):
            expected[row, col] = math.exp(-((row - 4) ** 2 + col**2) * 18 / 25)
    expected[0, 0], expected[4, 1] = 0.5, 2.0
    torch.testing.assert_close(heat, expected)


def test_gaussian_radius_is_cornernets_smallest_root() -> None:
    # A 10 × 10 box at overlap 0.7, by hand: both corners inside binds, 4·0.7·r² − 2·0.7·20·r − 0.3·100 = 0
    # taken as CornerNet takes it, r = (−28 + √(28² + 4·2.8·30)) / 2 = (−28 + √1120) / 2; the other two
    # cases give (20 + √(400 − 4·30/1.7)) / 2 ≈ 19.1 and (40 + √(1600 − 16·30)) / 2 ≈ 36.7.
    assert gaussian_radius(10.0, 10.0, 0.7) == pytest.approx((-28 + math.sqrt(1120)) / 2)
    # A 4 × 2 box at 0.1: the same case, (−1.2 + √(1.2² + 4·0.4·7.2)) / 2 = (−1.2 + 3.6) / 2.
    assert gaussian_radius(4.0, 2.0, 0.1) == pytest.approx(1.2)


def test_focal_loss_of_a_peak_and_a_neighbour_by_hand() -> None:
    target = torch.tensor([[[[1.0, 0.5, 0.0]]]])  # a peak, a cell on its gaussian, a background cell
    logits = torch.tensor([[[[2.0, 0.0, -1.0]]]])
    p = [1 / (1 + math.exp(-x)) for x in (2.0, 0.0, -1.0)]

    # CenterNet: −(1 − p)² log p at a peak; −(1 − t)⁴ p² log(1 − p) elsewhere; over the number of peaks.
    def negative(p: float, t: float) -> float:
        return -((1 - t) ** 4) * p**2 * math.log(1 - p)

    peak = -((1 - p[0]) ** 2) * math.log(p[0])
    expected = peak + negative(p[1], 0.5) + negative(p[2], 0.0)
    assert gaussian_focal_loss(logits, target).item() == pytest.approx(expected, rel=1e-6)
    # Without a peak the sum is divided by 1, not 0.
    expected = negative(p[0], 0.5) + negative(p[1], 0.25) + negative(p[2], 0.0)
    assert gaussian_focal_loss(logits, target / 2).item() == pytest.approx(expected, rel=1e-6)


def test_regression_loss_is_the_weighted_l1_error_at_the_centre_cells() -> None:
    boxes = torch.tensor([[1.2, 2.3, 0.5, 2.0, 4.0, 1.5, 0.3, 0.0, 0.0]])
    targets = build_targets([boxes], [torch.tensor([0])], GRID, 3, CONFIG)
    outputs = _empty_outputs()
    # (1.2, 2.3) is in cell (col 21, row 22).
    values = targets["regression"][0, 0]
    start = 0
    for name, size in REGRESSION_HEADS.items():
        outputs[name][0, :, 22, 21] = values[start : start + size]
        start += size
    exact = detection_loss(outputs, targets, CONFIG)
    assert exact["regression"].item() == pytest.approx(0.0, abs=1e-6)
    outputs["z"][0, 0, 22, 21] += 0.4  # 0.4 m too high
    outputs["size"][0, 1, 22, 21] -= 0.1  # log length 0.1 too small
    outputs["z"][0, 0, 5, 5] += 9.0  # away from every centre: not penalised
    off = detection_loss(outputs, targets, CONFIG)
    assert off["regression"].item() == pytest.approx(CONFIG.regression_weight * 0.5, rel=1e-5)
    assert off["total"].item() == pytest.approx(off["heatmap"].item() + off["regression"].item())
    assert off["heatmap"] == exact["heatmap"]
