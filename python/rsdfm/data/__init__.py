"""Dataset loading and BEV targets for multi-UAV collaborative perception.

- :class:`AirCoDataset` — nuScenes-layout datasets (``rsdfm simulate`` output, Air-Co-Pred) as samples of
  every UAV camera at one keyframe; see the team contract for the sample dict.
- :class:`DataConfig` — image size, BEV grids, temporal horizons, target classes.
- :func:`collate`, :func:`boxes_in_ground_frame`, :data:`CLASSES`.

Targets (:mod:`rsdfm.data.targets`): detection uses ``boxes``/``labels`` of all three classes; the
semantic / instance / centerness / offset / flow maps use ``DataConfig.segmentation_classes`` (vehicles
by default, as Fiery and PowerBEV). Short-range targets are the central crop
``DataConfig.short_range(maps)`` of the long-range maps.
"""

from __future__ import annotations

import importlib
from typing import Any

# Loaded on first use, so that importing `rsdfm.data.commands` (every `rsdfm` run) stays light.
_EXPORTS = {
    "CLASSES": "rsdfm.data.config",
    "DataConfig": "rsdfm.data.config",
    "label_of_category": "rsdfm.data.config",
    "AirCoDataset": "rsdfm.data.dataset",
    "collate": "rsdfm.data.dataset",
    "boxes_in_ground_frame": "rsdfm.data.targets",
}
__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        return getattr(importlib.import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
