"""Task heads on the fused BEV (their outputs are decoded by :mod:`rsdfm.models.postprocess`)."""

from rsdfm.models.heads.prediction import (
    PredictionHead,
    SpatioTemporalNet,
    prediction_targets,
    repeat_oldest,
    temporal_input,
    warp_to_present,
)
from rsdfm.models.heads.segmentation import InstanceHead, regression_loss, segmentation_loss

__all__ = [
    "InstanceHead",
    "PredictionHead",
    "SpatioTemporalNet",
    "prediction_targets",
    "regression_loss",
    "repeat_oldest",
    "segmentation_loss",
    "temporal_input",
    "warp_to_present",
]
