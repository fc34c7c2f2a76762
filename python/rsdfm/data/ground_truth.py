"""The ground truth an ego is scored against, in its own ground frame.

GT of an ego: the boxes seen by at least one UAV (``num_views_visible ≥ 1``), in the ego's ground frame,
inside its long-range grid. Training, evaluation and live sessions use the same GT for both methods, so
that the difference between them is what collaboration adds.
"""

from __future__ import annotations

import torch
from torch import Tensor

from rsdfm.data.sample import Batch
from rsdfm.data.targets import boxes_in_ground_frame
from rsdfm.geometry import BevGrid


def ego_ground_truth(batch: Batch, grid: BevGrid) -> tuple[list[Tensor], list[Tensor]]:
    """GT boxes ``[M, 9]`` and labels ``[M]`` of every ego of a collated batch, in ego order (b·N + i)."""
    boxes, labels = [], []
    poses = batch.ground_pose
    for b in range(poses.shape[0]):
        world = torch.as_tensor(batch.boxes[b]).reshape(-1, 9)
        visible = torch.as_tensor(batch.num_views_visible[b]) >= 1
        for i in range(poses.shape[1]):
            ego = torch.as_tensor(boxes_in_ground_frame(world, poses[b, i])).float().reshape(-1, 9)
            inside = (
                visible
                & (ego[:, 0] >= grid.x_min)
                & (ego[:, 0] < grid.x_max)
                & (ego[:, 1] >= grid.y_min)
                & (ego[:, 1] < grid.y_max)
            )
            boxes.append(ego[inside])
            labels.append(torch.as_tensor(batch.labels[b])[inside])
    return boxes, labels
