"""CenterPoint/BEVDet-style 3D detection head on the fused BEV.

Outputs per BEV cell (all ``[B, ·, Y, X]`` in the ego's ground frame): a heatmap logit per class, the
sub-cell offset (dx, dy) of the centre in cells, the centre height z (m), log(w, l, h) and (sin, cos) of
the yaw. Targets are gaussian heatmaps (gaussian focal loss) and the regressions at the centre cells (L1).
Decoding the boxes is the post-processor's (:func:`rsdfm.models.postprocess.decode_boxes`).
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from rsdfm.config import HeadConfig
from rsdfm.geometry import BevGrid
from rsdfm.models.heads.segmentation import output_bias
from rsdfm.models.postprocess import REGRESSION_HEADS


class CenterHead(nn.Module):
    """``F_fused [B, C, Y, X]`` → dict of ``heatmap [B, K, Y, X]`` logits and the regression maps."""

    def __init__(self, channels: int, num_classes: int, config: HeadConfig) -> None:
        super().__init__()
        hidden = config.head_channels
        self.shared = nn.Sequential(
            nn.Conv2d(channels, hidden, 3, padding=1, bias=False),
            nn.BatchNorm2d(hidden),
            nn.ReLU(inplace=True),
        )
        # Two branches: the class heatmaps, and all regressions together (split by REGRESSION_HEADS).
        outputs = {"heatmap": num_classes, "regression": sum(REGRESSION_HEADS.values())}
        self.branches = nn.ModuleDict(
            {
                name: nn.Sequential(
                    nn.Conv2d(hidden, hidden, 3, padding=1, bias=False),
                    nn.BatchNorm2d(hidden),
                    nn.ReLU(inplace=True),
                    nn.Conv2d(hidden, size, 1),
                )
                for name, size in outputs.items()
            }
        )
        # Start with a ~0.1 foreground prior so the focal loss does not drown in easy negatives.
        nn.init.constant_(output_bias(self.branches["heatmap"]), -math.log((1 - 0.1) / 0.1))

    def forward(self, fused: Tensor) -> dict[str, Tensor]:
        shared = self.shared(fused)
        regression = self.branches["regression"](shared)
        parts = regression.split(list(REGRESSION_HEADS.values()), dim=1)
        return {
            "heatmap": self.branches["heatmap"](shared),
            **dict(zip(REGRESSION_HEADS, parts, strict=True)),
        }


def gaussian_radius(length_cells: float, width_cells: float, min_overlap: float) -> float:
    """CenterNet's radius: the largest centre shift that keeps IoU ≥ ``min_overlap`` for a box this size.

    Three cases (both corners inside, both outside, one of each) each give a quadratic in the radius; the
    smallest root is the bound.
    """
    h, w, o = length_cells, width_cells, min_overlap
    b1, c1 = h + w, w * h * (1 - o) / (1 + o)
    r1 = (b1 + math.sqrt(b1**2 - 4 * c1)) / 2
    b2, c2 = 2 * (h + w), (1 - o) * w * h
    r2 = (b2 + math.sqrt(b2**2 - 16 * c2)) / 2
    a3, b3, c3 = 4 * o, -2 * o * (h + w), (o - 1) * w * h
    r3 = (b3 + math.sqrt(b3**2 - 4 * a3 * c3)) / 2
    return min(r1, r2, r3)


def draw_gaussian(heatmap: Tensor, col: int, row: int, radius: int) -> None:
    """Write ``exp(-d²/2σ²)`` (σ = (2r + 1)/6) around (col, row) into ``heatmap [Y, X]``, keeping the max."""
    height, width = heatmap.shape
    sigma = (2 * radius + 1) / 6
    offsets = torch.arange(-radius, radius + 1, dtype=heatmap.dtype)
    kernel = torch.exp(-(offsets[None, :] ** 2 + offsets[:, None] ** 2) / (2 * sigma**2))
    top, bottom = min(row, radius), min(height - row, radius + 1)
    left, right = min(col, radius), min(width - col, radius + 1)
    if bottom <= 0 or right <= 0 or top < 0 or left < 0:
        return
    patch = heatmap[row - top : row + bottom, col - left : col + right]
    torch.maximum(patch, kernel[radius - top : radius + bottom, radius - left : radius + right], out=patch)


def build_targets(
    boxes: list[Tensor], labels: list[Tensor], grid: BevGrid, num_classes: int, config: HeadConfig
) -> dict[str, Tensor]:
    """Training targets for a batch of egos.

    Args:
        boxes: per ego ``[M, 9]`` (x, y, z, w, l, h, yaw, vx, vy) in its ground frame; labels: ``[M]``.

    Returns:
        ``heatmap [B, K, Y, X]``, ``index [B, Mmax]`` (flat cell), ``mask [B, Mmax]`` and
        ``regression [B, Mmax, 8]`` in :data:`REGRESSION_HEADS` order.
    """
    height, width = grid.shape
    batch = len(boxes)
    most = max([1, *(len(b) for b in boxes)])
    heatmap = torch.zeros(batch, num_classes, height, width)
    index = torch.zeros(batch, most, dtype=torch.long)
    mask = torch.zeros(batch, most)
    regression = torch.zeros(batch, most, 8)
    for b, (ego_boxes, ego_labels) in enumerate(zip(boxes, labels, strict=True)):
        col_f, row_f = grid.to_cell(ego_boxes[:, 0].double(), ego_boxes[:, 1].double())
        for m in range(len(ego_boxes)):
            col, row = round(float(col_f[m])), round(float(row_f[m]))
            if not (0 <= col < width and 0 <= row < height):
                continue
            w, length, h = (float(v) for v in ego_boxes[m, 3:6])
            radius = gaussian_radius(length / grid.resolution, w / grid.resolution, config.gaussian_overlap)
            draw_gaussian(heatmap[b, int(ego_labels[m])], col, row, max(config.min_radius, int(radius)))
            yaw = float(ego_boxes[m, 6])
            index[b, m] = row * width + col
            mask[b, m] = 1.0
            regression[b, m] = torch.tensor(
                [
                    float(col_f[m]) - col,
                    float(row_f[m]) - row,
                    float(ego_boxes[m, 2]),
                    math.log(max(w, 1e-2)),
                    math.log(max(length, 1e-2)),
                    math.log(max(h, 1e-2)),
                    math.sin(yaw),
                    math.cos(yaw),
                ]
            )
    return {"heatmap": heatmap, "index": index, "mask": mask, "regression": regression}


def gaussian_focal_loss(logits: Tensor, target: Tensor) -> Tensor:
    """CenterNet's focal loss on gaussian targets (α = 2, β = 4), normalised by the number of peaks."""
    prob = logits.sigmoid().clamp(1e-4, 1 - 1e-4)
    positive = target.eq(1).float()
    negative_weight = (1 - target).pow(4)
    pos_loss = -(prob.log() * (1 - prob).pow(2) * positive).sum()
    neg_loss = -((1 - prob).log() * prob.pow(2) * negative_weight * (1 - positive)).sum()
    return (pos_loss + neg_loss) / positive.sum().clamp(min=1.0)


def _gather(maps: Tensor, index: Tensor) -> Tensor:
    """``maps [B, R, Y, X]``, ``index [B, M]`` flat cells → ``[B, M, R]``."""
    flat = maps.flatten(2)
    return flat.gather(2, index[:, None, :].expand(-1, flat.shape[1], -1)).transpose(1, 2)


def detection_loss(
    outputs: dict[str, Tensor], targets: dict[str, Tensor], config: HeadConfig
) -> dict[str, Tensor]:
    """Gaussian focal loss on the heatmap + weighted L1 on the regressions at the GT centre cells."""
    heatmap = gaussian_focal_loss(outputs["heatmap"], targets["heatmap"])
    predicted = torch.cat([outputs[name] for name in REGRESSION_HEADS], dim=1)
    gathered = _gather(predicted, targets["index"])
    mask = targets["mask"][..., None]
    l1 = ((gathered - targets["regression"]).abs() * mask).sum() / mask.sum().clamp(min=1.0)
    regression = config.regression_weight * l1
    return {"heatmap": heatmap, "regression": regression, "total": heatmap + regression}
