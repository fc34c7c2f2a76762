"""The data side of a run's configuration: image size, BEV grids, temporal horizons and target classes."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from rsdfm.geometry import BevGrid

# Detection classes, in label order (``labels`` in a sample index this tuple).
CLASSES = ("vehicle", "bicycle", "pedestrian")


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


@dataclass
class DataConfig:
    """How samples are read and which targets are built.

    Attributes:
        image_size: ``(W, H)`` of the images the model sees; stored images are resized to cover it and
            centre-cropped, and K is adjusted to match.
        half_extent, resolution: the long-range BEV grid ``[-half_extent, half_extent]²`` at ``resolution``
            metres per cell in each UAV's ground frame (the paper: 75 m at 0.75 m → 200 × 200).
        short_half_extent: the short range, the central ``[-short, short]²`` window of the long grid.
        past_frames, future_frames: temporal targets cover ``past_frames`` keyframes before the sample,
            the sample itself and ``future_frames`` after it (T = past + 1 + future). The defaults follow
            PowerBEV: 3 observed frames (2 past + present, 1 s) and 4 future frames (2 s) at 2 Hz.
        segmentation_classes: labels (names from CLASSES) drawn into the semantic, instance, centerness,
            offset and flow targets. Fiery and PowerBEV segment vehicles only, the default here; note that
            Fiery's "vehicle" also includes bicycles, which are their own class here.
        min_views_visible: ``boxes`` holds the present annotations seen by at least this many UAVs (from
            the render's visibility); the BEV maps hold a track from the first step of the window at which
            it was seen so (as Fiery, a track once seen stays while occluded). 0 keeps everything,
            including objects no UAV can see.
        centerness_sigma: std of the Gaussian centerness target, in cells.
        cameras: camera channels in sample order (None: every camera channel, sorted by name).
        version: the table directory (None: the single ``v1.0-*`` under the root).
    """

    image_size: tuple[int, int] = (352, 198)
    half_extent: float = 75.0
    resolution: float = 0.75
    short_half_extent: float = 37.5
    past_frames: int = 2
    future_frames: int = 4
    segmentation_classes: tuple[str, ...] = ("vehicle",)
    min_views_visible: int = 1
    centerness_sigma: float = 2.0
    cameras: tuple[str, ...] | None = None
    version: str | None = None

    @property
    def grid(self) -> BevGrid:
        """The long-range grid."""
        return BevGrid.square(self.half_extent, self.resolution)

    @property
    def short_grid(self) -> BevGrid:
        """The short-range grid (the central crop of the long one)."""
        return BevGrid.square(self.short_half_extent, self.resolution)

    def short_range(self, maps: Any) -> Any:
        """The short-range window ``[..., Y_s, X_s]`` of long-range maps ``[..., Y, X]`` (a view, no copy)."""
        rows, cols = self.grid.central_crop(self.short_half_extent)
        return maps[..., rows, cols]

    @property
    def time_steps(self) -> int:
        """T = past + present + future frames."""
        return self.past_frames + 1 + self.future_frames

    @property
    def segmentation_labels(self) -> tuple[int, ...]:
        """Label ids of ``segmentation_classes``."""
        unknown = [c for c in self.segmentation_classes if c not in CLASSES]
        if unknown:
            from rsdfm.errors import UsageError

            raise UsageError(f"unknown segmentation classes {unknown}; choose from {CLASSES}")
        return tuple(CLASSES.index(c) for c in self.segmentation_classes)
