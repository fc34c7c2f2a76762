"""What every ego of a batch is trained and scored against, per task, in ego order (row b·N + i is UAV i
of frame b) and in that ego's ground frame (the present one, for the prediction's whole window)."""

from __future__ import annotations

from torch import Tensor

from rsdfm.config import RunConfig
from rsdfm.data.config import CLASSES
from rsdfm.data.ground_truth import ego_ground_truth
from rsdfm.data.sample import Batch
from rsdfm.models.heads.detection import build_targets
from rsdfm.models.heads.prediction import prediction_targets


def ego_detection_targets(batch: Batch, config: RunConfig) -> dict[str, Tensor]:
    """The detection head's heat-map and regression targets of every ego, drawn from its GT boxes."""
    grid = config.grid.long_grid
    boxes, labels = ego_ground_truth(batch, grid)
    return build_targets(boxes, labels, grid, len(CLASSES), config.model.head)


def ego_segmentation_targets(batch: Batch) -> dict[str, Tensor]:
    """The present keyframe's ``instance``, ``semantic`` ``[B·N, Y, X]``, ``centerness [B·N, 1, Y, X]``
    and ``offset [B·N, 2, Y, X]`` (the loader's :class:`~rsdfm.data.sample.SegmentationTargets`)."""
    if batch.segmentation is None:
        raise ValueError("the batch has no segmentation targets (its dataset's tasks lack seg)")
    maps = batch.segmentation
    return {
        name: getattr(maps, name).flatten(0, 1) for name in ("instance", "semantic", "centerness", "offset")
    }


def ego_prediction_targets(batch: Batch, past_frames: int) -> dict[str, Tensor]:
    """The present and future keyframes' ``segmentation``, ``instance`` ``[B·N, F + 1, Y, X]``, ``flow
    [B·N, F + 1, 2, Y, X]`` and ``valid [B·N, F + 1]`` (False past the scene's end), as
    :func:`~rsdfm.models.heads.prediction.prediction_targets` builds them."""
    if batch.prediction is None:
        raise ValueError("the batch has no prediction targets (its dataset's tasks lack pred)")
    maps = batch.prediction
    uavs = maps.instance.shape[1]
    return prediction_targets(
        maps.instance.flatten(0, 1),
        maps.flow.flatten(0, 1),
        maps.time_valid.repeat_interleave(uavs, dim=0),
        past_frames,
    )
