"""The data side of a run's configuration: the BEV grid, the temporal horizons and target classes.

:class:`GridConfig` is the one place of the BEV grid: the model builds its feature maps on it and the
dataset draws its targets on it. :class:`DataConfig` is the run config's ``data`` section. Which
targets a sample carries follows the run's tasks (:data:`TASKS`).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from fnmatch import fnmatchcase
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


def map_category(name: str, category_map: Mapping[str, str | None] | None) -> tuple[bool, int | None]:
    """``(mapped, label)`` of a category name under ``data.category_map``: the first glob pattern that
    matches it (case-sensitive) gives its class, or None where the map leaves it out on purpose; no match
    is ``(False, None)``, an unmapped category. Without a map, :func:`label_of_category` decides (what it
    drops counts as unmapped)."""
    if category_map is None:
        label = label_of_category(name)
        return label is not None, label
    for pattern, target in category_map.items():
        if fnmatchcase(name, pattern):
            return True, None if target is None else CLASSES.index(target)
    return False, None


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
            at 2 Hz (the seconds follow the dataset's keyframe interval, see ``timestamp_unit``). The
            prediction targets span the window; the segmentation targets use its past to keep a track
            once seen (below).
        segmentation_classes: labels (names from CLASSES) drawn into the segmentation and prediction
            maps. Fiery and PowerBEV segment vehicles only, the default here; note that Fiery's
            "vehicle" also includes bicycles, which are their own class here.
        min_views_visible: with ``visibility: any_view``, ``boxes`` holds the present annotations seen by
            at least this many UAVs (from the render's visibility); the BEV maps hold a track from the
            first step of the window at which it was seen so (as Fiery, a track once seen stays while
            occluded). 0 keeps everything, including objects no UAV can see.
        visibility: which annotations count as seen. ``any_view`` (ours): by ``min_views_visible`` above
            (datasets without our per-view counts: the cameras whose image holds the box centre).
            ``dhd`` (DHD's and PowerBEV's loaders): an annotation is seen when its ``visibility_token`` is
            2–4 (over 40 % visible) or its track was seen at an earlier keyframe of the window; and the
            instance / flow targets after the present keyframe hold only tracks seen up to it (a vehicle
            first seen in the future is no target; FIERY's loader has no such rule, so ``any_view``
            keeps it).
        category_map: glob patterns (``fnmatch``, case-sensitive) → class name of CLASSES, or null to
            leave a category out on purpose; the first matching pattern wins. None: nuScenes' names
            (:func:`label_of_category`). An annotation no pattern matches is left out and its category
            counted and reported once when the dataset loads.
        refine_tracks: repair the GT tracks of the window before the instance targets are drawn, as DHD
            does: a step a track misses after its first appearance repeats its previous box, and a move
            of at most 1 m in x and in y from its (refined) previous box is jitter: the previous box is
            kept.
        timestamp_unit: what the tables' timestamps count. ``auto``: inferred from the median keyframe
            step (the unit under which keyframes are 0.05–2 s apart, microseconds first, as nuScenes);
            one line says what was inferred. Velocities from neighbouring annotations and the seconds
            of the horizons follow it.
        image_crop, crop_top: how stored images become the model's input size. ``centre``: scaled to
            cover it, then centre-cropped. ``top``: scaled to cover it, centred horizontally, and
            ``crop_top`` rows cut from the top (None: as many as leave the bottom rows, which for
            1600×900 → 480×224 is DHD's 46). ``none``: resized to it (the aspect may change).
        centerness_sigma: std of the Gaussian centerness target, in cells.
        cameras: camera channels in sample order (None: every camera channel of the tables, in natural
            order).
        version: the table directory (None: the single ``v1.0-*`` of the dataset folder).
        split_file: where the scene splits are (a ``splits.json`` or DHD's ``splits.py``; None: looked
            for beside the tables, see :mod:`rsdfm.data.splits`).
    """

    past_frames: int = Field(2, ge=0)
    future_frames: int = Field(4, ge=0)
    segmentation_classes: tuple[str, ...] = ("vehicle",)
    min_views_visible: int = Field(1, ge=0)
    visibility: Literal["any_view", "dhd"] = "any_view"
    category_map: dict[str, str | None] | None = None
    refine_tracks: bool = False
    timestamp_unit: Literal["auto", "us", "100ns", "ns", "ms"] = "auto"
    image_crop: Literal["centre", "top", "none"] = "centre"
    crop_top: int | None = Field(None, ge=0)
    centerness_sigma: float = Field(2.0, gt=0)
    cameras: tuple[str, ...] | None = None
    version: str | None = None
    split_file: str | None = None

    @field_validator("category_map")
    @classmethod
    def _known_targets(cls, mapping: dict[str, str | None] | None) -> dict[str, str | None] | None:
        if mapping is None:
            return None
        unknown = [target for target in mapping.values() if target is not None and target not in CLASSES]
        if unknown:
            raise ValueError(f"map categories to one of {', '.join(CLASSES)} or null (got {unknown[0]!r})")
        return mapping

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


#: Seconds per tick of each ``data.timestamp_unit``, in the order ``auto`` tries them.
TIMESTAMP_UNITS = {"us": 1e-6, "100ns": 1e-7, "ms": 1e-3, "ns": 1e-9}
#: The keyframe intervals ``auto`` accepts (seconds): 20 Hz to 0.5 Hz.
KEYFRAME_INTERVAL_RANGE = (0.05, 2.0)
