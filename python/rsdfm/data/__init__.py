"""Dataset loading and BEV targets for multi-UAV collaborative perception.

- :class:`AirCoDataset` — nuScenes-layout datasets (``rsdfm simulate`` output, Air-Co-Pred) as samples of
  every UAV camera at one keyframe; :func:`make_dataset` builds the one a run config describes.
- :class:`Sample` / :class:`Batch` (:func:`collate`) — what it yields: fields, shapes, dtypes and frames
  in :mod:`rsdfm.data.sample`; the BEV targets are built only for the run's tasks.
- :class:`GridConfig` (the BEV grid), :class:`DataConfig` (the ``data`` section), :data:`CLASSES`,
  :data:`TASKS`, :func:`boxes_in_ground_frame`.

Targets (:mod:`rsdfm.data.targets`): detection uses ``boxes``/``labels`` of all three classes; the
segmentation and prediction maps use ``DataConfig.segmentation_classes`` (vehicles by default, as Fiery
and PowerBEV). Short-range targets are the central crop ``GridConfig.short_range(maps)`` of the
long-range maps.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:  # what `__getattr__` loads, for the type checker (re-exported: `X as X`)
    from rsdfm.data.config import CLASSES as CLASSES
    from rsdfm.data.config import TASKS as TASKS
    from rsdfm.data.config import DataConfig as DataConfig
    from rsdfm.data.config import GridConfig as GridConfig
    from rsdfm.data.config import label_of_category as label_of_category
    from rsdfm.data.dataset import AirCoDataset as AirCoDataset
    from rsdfm.data.dataset import make_dataset as make_dataset
    from rsdfm.data.sample import Batch as Batch
    from rsdfm.data.sample import Sample as Sample
    from rsdfm.data.sample import collate as collate
    from rsdfm.data.targets import boxes_in_ground_frame as boxes_in_ground_frame

# Loaded on first use, so that importing `rsdfm.data.commands` (every `rsdfm` run) stays light.
_EXPORTS = {
    "CLASSES": "rsdfm.data.config",
    "TASKS": "rsdfm.data.config",
    "DataConfig": "rsdfm.data.config",
    "GridConfig": "rsdfm.data.config",
    "label_of_category": "rsdfm.data.config",
    "AirCoDataset": "rsdfm.data.dataset",
    "make_dataset": "rsdfm.data.dataset",
    "Batch": "rsdfm.data.sample",
    "Sample": "rsdfm.data.sample",
    "collate": "rsdfm.data.sample",
    "boxes_in_ground_frame": "rsdfm.data.targets",
}
__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        return getattr(importlib.import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
