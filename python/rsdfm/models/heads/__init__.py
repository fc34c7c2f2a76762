"""Task heads on the fused BEV."""

from rsdfm.models.heads.prediction import (
    PredictionHead,
    SpatioTemporalNet,
    instance_tracks,
    prediction_targets,
    propagate_instances,
    repeat_oldest,
    temporal_input,
    warp_to_present,
)
from rsdfm.models.heads.segmentation import (
    InstanceHead,
    Instances,
    find_instance_centres,
    group_cells,
    instances_from_centres,
    regression_loss,
    segmentation_loss,
)

__all__ = [
    "InstanceHead",
    "Instances",
    "PredictionHead",
    "SpatioTemporalNet",
    "find_instance_centres",
    "group_cells",
    "instance_tracks",
    "instances_from_centres",
    "prediction_targets",
    "propagate_instances",
    "regression_loss",
    "repeat_oldest",
    "segmentation_loss",
    "temporal_input",
    "warp_to_present",
]
