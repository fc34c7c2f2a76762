"""Dataset loading and BEV targets for multi-UAV collaborative perception.

- :class:`AirCoDataset` — nuScenes-layout datasets (``rsdfm simulate`` output, Air-Co-Pred) as samples of
  every UAV camera at one keyframe; see the team contract for the sample dict.
- :class:`DataConfig` — image size, BEV grids, temporal horizons, target classes.
- :func:`collate`, :func:`boxes_in_ground_frame`, :data:`CLASSES`.

Targets (:mod:`rsdfm.data.targets`): detection uses ``boxes``/``labels`` of all three classes; the
semantic / instance / centerness / offset / flow maps use ``DataConfig.segmentation_classes`` (vehicles
by default, as Fiery and PowerBEV). Short-range targets are the central crop
``DataConfig.grid.central_crop(DataConfig.short_half_extent)`` of the long-range maps.
"""

from rsdfm.data.config import CLASSES, DataConfig, label_of_category
from rsdfm.data.dataset import AirCoDataset, collate
from rsdfm.data.targets import boxes_in_ground_frame

__all__ = ["CLASSES", "AirCoDataset", "DataConfig", "boxes_in_ground_frame", "collate", "label_of_category"]
