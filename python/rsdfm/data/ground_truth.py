"""The ground truth an ego is scored against, in its own ground frame.

GT of an ego: the boxes seen by at least one UAV (``num_views_visible ≥ 1``), in the ego's ground frame,
inside its long-range grid (:func:`ego_ground_truth`); with the segmentation and prediction tasks, the
loader's instance maps of its view and their centre tracks (:func:`instance_truth`). Training, evaluation
and live sessions use the same GT for both methods, so that the difference between them is what
collaboration adds.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from rsdfm.data.sample import Batch, Sample
from rsdfm.data.targets import boxes_in_ground_frame
from rsdfm.data.tracks import instance_tracks, metric_tracks
from rsdfm.geometry import BevGrid

if TYPE_CHECKING:
    from torch import Tensor


def view_ground_truth(
    boxes: np.ndarray,
    labels: np.ndarray,
    num_views_visible: np.ndarray,
    ground_pose: np.ndarray,
    grid: BevGrid,
) -> tuple[np.ndarray, np.ndarray]:
    """GT of one ego: of a keyframe's world ``boxes [M, 9]`` (float32), ``labels [M]`` and
    ``num_views_visible [M]``, those seen by a UAV and inside ``grid`` in the ego's ground frame at
    ``ground_pose [3]``, as ``(boxes [K, 9] float32 in that frame, labels [K])``."""
    ego = boxes_in_ground_frame(boxes.reshape(-1, 9), ground_pose).astype(np.float32, copy=False)
    inside = (
        (num_views_visible >= 1)
        & (ego[:, 0] >= grid.x_min)
        & (ego[:, 0] < grid.x_max)
        & (ego[:, 1] >= grid.y_min)
        & (ego[:, 1] < grid.y_max)
    )
    return ego[inside], labels[inside]


def ego_ground_truth(batch: Batch, grid: BevGrid) -> tuple[list[Tensor], list[Tensor]]:
    """GT boxes ``[M, 9]`` and labels ``[M]`` of every ego of a collated batch, in ego order (b·N + i)
    (:func:`view_ground_truth` of each)."""
    import torch

    boxes, labels = [], []
    poses = batch.ground_pose.numpy()
    for b in range(poses.shape[0]):
        world, seen = batch.boxes[b].numpy(), batch.num_views_visible[b].numpy()
        for i in range(poses.shape[1]):
            ego, kinds = view_ground_truth(world, batch.labels[b].numpy(), seen, poses[b, i], grid)
            boxes.append(torch.from_numpy(ego))
            labels.append(torch.from_numpy(kinds))
    return boxes, labels


@dataclass(frozen=True)
class InstanceTruth:
    """The GT instances of one ego in one frame, in its ground frame (the dataset's targets).

    Attributes:
        instances: ``[Y, X]`` int64 instance ids of the present keyframe (0 background).
        semantic: ``[Y, X]`` int64 classes (0 background, 1 + index in ``data.segmentation_classes``).
        future_instances: with ``pred``, ``[F + 1, Y, X]`` int64 ids of the present and future keyframes,
            all in the present ground frame, else None.
        future_valid: with ``pred``, ``[F + 1]`` bool, False past the scene's end, else None.
        track_ids: with ``pred``, ``[I]`` the ids of ``future_instances`` (ascending), else None.
        tracks: with ``pred``, ``[I, F + 1, 2]`` float64 (x, y) metres of their centres (mean cell), NaN
            where absent, else None.
    """

    instances: np.ndarray
    semantic: np.ndarray
    future_instances: np.ndarray | None = None
    future_valid: np.ndarray | None = None
    track_ids: np.ndarray | None = None
    tracks: np.ndarray | None = None


def instance_truth(sample: Sample, grid: BevGrid, past_frames: int) -> list[InstanceTruth] | None:
    """Per view of ``sample`` its :class:`InstanceTruth`; None when the sample has no segmentation
    targets (a detection-only model's dataset).

    The present and future keyframes are those from index ``past_frames`` on of the loader's temporal
    maps (as the prediction head's targets take them)."""
    if sample.segmentation is None:
        return None
    present = sample.segmentation
    if sample.prediction is None:
        return [
            InstanceTruth(ids.numpy(), semantic.numpy())
            for ids, semantic in zip(present.instance, present.semantic, strict=True)
        ]
    future = sample.prediction.instance[:, past_frames:].long().numpy()
    valid = sample.prediction.time_valid[past_frames:].bool().numpy()
    truths = []
    for view, ids in enumerate(future):
        track_ids, centres = instance_tracks(ids)
        truths.append(
            InstanceTruth(
                present.instance[view].numpy(),
                present.semantic[view].numpy(),
                ids,
                valid,
                track_ids,
                metric_tracks(centres, grid),
            )
        )
    return truths
