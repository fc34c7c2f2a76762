"""The data side of a run's configuration: the BEV grid, the temporal horizons and target classes.

:class:`GridConfig` is the one place of the BEV grid: the model builds its feature maps on it and the
dataset draws its targets on it. :class:`DataConfig` is the run config's ``data`` section. Which
targets a sample carries follows the run's tasks (:data:`TASKS`).
"""

from __future__ import annotations

import math
from typing import Any, Literal, Self

from pydantic import Field, field_validator, model_validator

from rsdfm.config_base import Section
from rsdfm.geometry import BevGrid

# Detection classes, in label order (``labels`` in a sample index this tuple).
CLASSES = ("vehicle", "bicycle", "pedestrian")

# What a model is trained and evaluated on: 3D detection, BEV instance segmentation of the present frame,
# and instance prediction over the future frames (FIERY / PowerBEV).
Task = Literal["det", "seg", "pred"]
TASKS: tuple[Task, ...] = ("det", "seg", "pred")


def label_of_category(name: str) -> int | None:
    """Our label of a nuScenes category name, or None for categories we do not use.

    ``vehicle.bicycle`` and ``vehicle.motorcycle`` are bicycles, every other ``vehicle.*`` is a vehicle,
    every ``human.pedestrian.*`` a pedestrian; animals and movable/static objects are dropped.
    """
    if name in ("vehicle.bicycle", "vehicle.motorcycle", "bicycle", "motorcycle"):
        return 1
    if name.startswith("vehicle") or name in ("car", "truck", "bus", "van"):
        return 0
    if name.startswith("human.pedestrian") or name in ("pedestrian", "walker"):
        return 2
    return None


class GridConfig(Section):
    """The BEV grid of every UAV ground frame, in metres (the run config's ``grid`` section).

    Attributes:
        half_extent, resolution: the long range ``[-half_extent, half_extent]²`` at ``resolution`` metres
            per cell (the paper: 75 m at 0.75 m → 200 × 200).
        short_half_extent: the short range, the central ``[-short, short]²`` window of the long one.
        z_min, z_max: the heights above ground pooled into each BEV cell.
    """

    half_extent: float = Field(75.0, gt=0)
    resolution: float = Field(0.75, gt=0)
    short_half_extent: float = Field(37.5, gt=0)
    z_min: float = 0.0
    z_max: float = 10.0

    @model_validator(mode="after")
    def _consistent(self) -> Self:
        cells = 2 * self.half_extent / self.resolution
        if not math.isclose(cells, round(cells), abs_tol=1e-6):
            raise ValueError(f"half_extent={self.half_extent:g} must be a multiple of resolution / 2")
        if self.short_half_extent > self.half_extent:
            raise ValueError("short_half_extent must not exceed half_extent")
        if self.z_max <= self.z_min:
            raise ValueError("z_max must be above z_min")
        return self

    @property
    def long_grid(self) -> BevGrid:
        """The long-range grid."""
        return BevGrid.square(self.half_extent, self.resolution)

    @property
    def short_grid(self) -> BevGrid:
        """The short-range grid (the central crop of the long one)."""
        return BevGrid.square(self.short_half_extent, self.resolution)

    def short_range(self, maps: Any) -> Any:
        """The short-range window ``[..., Y_s, X_s]`` of long-range maps ``[..., Y, X]`` (a view, no copy)."""
        rows, cols = self.long_grid.central_crop(self.short_half_extent)
        return maps[..., rows, cols]


class DataConfig(Section):
    """How samples are read and how their targets are drawn (the run config's ``data`` section).

    Attributes:
        past_frames, future_frames: the temporal window covers ``past_frames`` keyframes before the
            sample, the sample itself and ``future_frames`` after it (T = past + 1 + future). The
            defaults follow PowerBEV: 3 observed frames (2 past + present, 1 s) and 4 future frames (2 s)
            at 2 Hz. The prediction targets span the window; the segmentation targets use its past to
            keep a track once seen (below).
        segmentation_classes: labels (names from CLASSES) drawn into the segmentation and prediction
            maps. Fiery and PowerBEV segment vehicles only, the default here; note that Fiery's
            "vehicle" also includes bicycles, which are their own class here.
        min_views_visible: ``boxes`` holds the present annotations seen by at least this many UAVs (from
            the render's visibility); the BEV maps hold a track from the first step of the window at which
            it was seen so (as Fiery, a track once seen stays while occluded). 0 keeps everything,
            including objects no UAV can see.
        centerness_sigma: std of the Gaussian centerness target, in cells.
        cameras: camera channels in sample order (None: every camera channel, sorted by name).
        version: the table directory (None: the single ``v1.0-*`` under the root).
    """

    past_frames: int = Field(2, ge=0)
    future_frames: int = Field(4, ge=0)
    segmentation_classes: tuple[str, ...] = ("vehicle",)
    min_views_visible: int = Field(1, ge=0)
    centerness_sigma: float = Field(2.0, gt=0)
    cameras: tuple[str, ...] | None = None
    version: str | None = None

    @field_validator("segmentation_classes")
    @classmethod
    def _known_classes(cls, names: tuple[str, ...]) -> tuple[str, ...]:
        unknown = [name for name in names if name not in CLASSES]
        if unknown or not names:
            raise ValueError(f"choose one or more of {', '.join(CLASSES)} (got {list(names)})")
        return names

    @property
    def time_steps(self) -> int:
        """T = past + present + future frames."""
        return self.past_frames + 1 + self.future_frames

    @property
    def segmentation_labels(self) -> tuple[int, ...]:
        """Label ids of ``segmentation_classes``."""
        return tuple(CLASSES.index(c) for c in self.segmentation_classes)
