"""What the dataset yields: one :class:`Sample` per keyframe, seen by N UAV cameras, and its batched form.

Frames: ``world`` is the dataset's world frame (right-handed, z up); each UAV's ground frame is given by
its ``ground_pose`` (docs/design.md §3); BEV maps are ``[..., Y, X]`` on the run's long-range grid in that
UAV's ground frame (row ↔ y, column ↔ x). Box rows are ``x, y, z, w, l, h, yaw, vx, vy`` (metres,
radians, m/s). Instance ids are sample-local, 1..K, the same for a track at every time step and in every
UAV's maps; 0 is background.

The annotations (``boxes``, ``labels``, ``num_views_visible``) are in every sample: detection trains on
them (its heat-map targets are drawn per ego from them, in :mod:`rsdfm.models.heads.detection`) and every
task's evaluation reads them. The BEV instance targets are built only for the tasks of the run
(``model.tasks``): ``segmentation`` for ``seg``, ``prediction`` for ``pred``, ``box_instance`` for either.
With ``pred`` a sample also carries the camera inputs of its past keyframes (``past``), from which the
model builds the fused BEVs its prediction head sees.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, TypeVar

import numpy as np

if TYPE_CHECKING:
    import torch
    from torch import Tensor

T = TypeVar("T")
TargetsT = TypeVar("TargetsT", "SegmentationTargets", "PredictionTargets", "PastFrames")


@dataclass(frozen=True)
class SegmentationTargets:
    """Instance segmentation targets of the present frame, per UAV (``[B, N, …]`` once batched).

    Attributes:
        instance: ``[N, Y, X]`` int64, instance ids; a box marks the cells whose centres it covers (and,
            smaller than a cell, the cell of its centre).
        semantic: ``[N, Y, X]`` int64, 0 background, 1 + index in ``data.segmentation_classes``.
        centerness: ``[N, 1, Y, X]`` float32, max over instances of exp(−d² / 2σ²), d in cells from the
            box centre.
        offset: ``[N, 2, Y, X]`` float32, (dx, dy) in cells from each instance cell to its box centre; 0
            off instances.
    """

    instance: Tensor
    semantic: Tensor
    centerness: Tensor
    offset: Tensor


@dataclass(frozen=True)
class PredictionTargets:
    """Instance prediction targets over the window of T = past + 1 + future keyframes (step
    ``data.past_frames`` is the present), per UAV (``[B, N, …]``, ``time_valid [B, T]`` once batched).

    Attributes:
        instance: ``[N, T, Y, X]`` int64, instance ids at each step.
        flow: ``[N, T, 2, Y, X]`` float32, backward flow: (dx, dy) in cells from an instance's centre at
            t to its centre at t − 1, on its cells at t; NaN (unknown: FIERY's ignore) on the cells of
            an instance new at t (absent at t − 1, as every instance at t = 0), 0 off instances.
        time_valid: ``[T]`` bool, False for steps before the scene's first or after its last keyframe
            (their maps are empty).
    """

    instance: Tensor
    flow: Tensor
    time_valid: Tensor


@dataclass(frozen=True)
class PastFrames:
    """The camera inputs of the P = ``data.past_frames`` keyframes before a sample, oldest first, in the
    layout of the sample's own (``[B, P, N, …]``, ``valid [B, P]`` once batched).

    A keyframe before the scene's first does not exist: its entry repeats the inputs of the oldest one
    that does (the scene's first keyframe, which may be the sample itself) and is marked invalid, so the
    model repeats that frame's BEV as the first keyframes of a live session do.

    Attributes:
        images: ``[P, N, 3, H, W]``; intrinsics: ``[P, N, 3, 3]``; cam_to_world: ``[P, N, 4, 4]``;
            ground_pose: ``[P, N, 3]``; altitude: ``[P, N]``: as the fields of :class:`Sample`.
        valid: ``[P]`` bool, False for the keyframes before the scene's first.
    """

    images: Tensor
    intrinsics: Tensor
    cam_to_world: Tensor
    ground_pose: Tensor
    altitude: Tensor
    valid: Tensor


#: The array fields of a :class:`Keyframe` (tensors of the same names in a :class:`Sample`).
KEYFRAME_ARRAYS = (
    "images",
    "intrinsics",
    "cam_to_world",
    "ground_pose",
    "altitude",
    "boxes",
    "labels",
    "num_views_visible",
)


@dataclass(frozen=True)
class Keyframe:
    """A :class:`Sample`'s camera inputs and annotations as numpy arrays (the same values, float32 as its
    tensors): what a process that does not import torch reads of a dataset (a UAV running its ONNX
    export).

    Attributes:
        images, intrinsics, cam_to_world, ground_pose, altitude, boxes, labels, num_views_visible,
        sample_token, scene_token, timestamp_us: as :class:`Sample`'s.
    """

    images: np.ndarray
    intrinsics: np.ndarray
    cam_to_world: np.ndarray
    ground_pose: np.ndarray
    altitude: np.ndarray
    boxes: np.ndarray
    labels: np.ndarray
    num_views_visible: np.ndarray
    sample_token: str
    scene_token: str
    timestamp_us: int


@dataclass(frozen=True)
class Sample:
    """One keyframe of one scene, seen by every UAV camera (N of them, in ``data.cameras`` order).

    Attributes:
        images: ``[N, 3, H, W]`` float32 in [0, 1], resized to cover the model's input size, then
            centre-cropped.
        intrinsics: ``[N, 3, 3]`` float32, K of ``images`` in pixels (pixel corners at integers).
        cam_to_world: ``[N, 4, 4]`` float32, OpenCV camera → world.
        ground_pose: ``[N, 3]`` float32, each UAV ground frame's SE(2) pose ``(x, y, yaw)`` in the world.
        altitude: ``[N]`` float32, camera height above ground (metres).
        boxes: ``[M, 9]`` float32, world frame: the present annotations seen by at least
            ``data.min_views_visible`` UAVs.
        labels: ``[M]`` int64, index in :data:`~rsdfm.data.config.CLASSES`.
        num_views_visible: ``[M]`` int64, how many UAVs see each box.
        sample_token, scene_token: nuScenes tokens; timestamp_us: the keyframe's time (microseconds).
        box_instance: ``[M]`` int64, each box's instance id in the BEV maps (0: not a segmentation class
            or not yet seen); with ``seg`` or ``pred``, else None.
        segmentation: with ``seg``, else None.
        prediction: with ``pred``, else None.
        past: the inputs of the past keyframes, with ``pred`` and ``data.past_frames`` ≥ 1, else None.
    """

    images: Tensor
    intrinsics: Tensor
    cam_to_world: Tensor
    ground_pose: Tensor
    altitude: Tensor
    boxes: Tensor
    labels: Tensor
    num_views_visible: Tensor
    sample_token: str
    scene_token: str
    timestamp_us: int
    box_instance: Tensor | None = None
    segmentation: SegmentationTargets | None = None
    prediction: PredictionTargets | None = None
    past: PastFrames | None = None


@dataclass(frozen=True)
class Batch:
    """B samples: the camera tensors stacked (``[B, N, …]``), the per-sample box lists kept as lists of
    length B (their M differ), the identifiers as lists, and the targets and past inputs stacked
    (``[B, N, …]``, ``[B, P, N, …]``)."""

    images: Tensor
    intrinsics: Tensor
    cam_to_world: Tensor
    ground_pose: Tensor
    altitude: Tensor
    boxes: list[Tensor]
    labels: list[Tensor]
    num_views_visible: list[Tensor]
    sample_token: list[str]
    scene_token: list[str]
    timestamp_us: list[int]
    box_instance: list[Tensor] | None = None
    segmentation: SegmentationTargets | None = None
    prediction: PredictionTargets | None = None
    past: PastFrames | None = None

    def to(self, device: torch.device | str, non_blocking: bool = False) -> Batch:
        """The batch with every tensor (camera inputs, box lists, targets, past inputs) on ``device``;
        ``non_blocking`` copies from pinned host memory asynchronously. The identifiers stay as they are;
        tensors already on ``device`` are the same tensors."""
        return _map_tensors(self, lambda t: t.to(device, non_blocking=non_blocking))

    def pin_memory(self) -> Batch:
        """The batch in page-locked host memory (what a ``DataLoader(pin_memory=True)`` calls), from
        which :meth:`to` a GPU copies asynchronously."""
        return _map_tensors(self, lambda t: t.pin_memory())


def _map_tensors(value: T, move: Callable[[Tensor], Tensor]) -> T:
    """``value`` with ``move`` applied to every tensor in it (itself, in a list, in a dataclass's
    fields, nested); anything else unchanged."""
    import torch

    if isinstance(value, torch.Tensor):
        return move(value)  # type: ignore[return-value]
    if isinstance(value, list):
        return [_map_tensors(item, move) for item in value]  # type: ignore[return-value]
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        changes = {
            field.name: _map_tensors(getattr(value, field.name), move) for field in dataclasses.fields(value)
        }
        return dataclasses.replace(value, **changes)
    return value


def _stack_targets(targets: list[TargetsT | None]) -> TargetsT | None:
    """Every tensor of a list of target sets (or past inputs) stacked along a new batch dimension (None
    stays None)."""
    import torch

    if targets[0] is None:
        return None
    kind = type(targets[0])
    return kind(
        **{
            field.name: torch.stack([getattr(t, field.name) for t in targets])
            for field in dataclasses.fields(kind)
        }
    )


def collate(samples: list[Sample]) -> Batch:
    """Samples of one dataset (the same tasks) → a :class:`Batch`."""
    import torch

    def stacked(name: str) -> Tensor:
        return torch.stack([getattr(s, name) for s in samples])

    box_instances = [s.box_instance for s in samples if s.box_instance is not None]
    return Batch(
        images=stacked("images"),
        intrinsics=stacked("intrinsics"),
        cam_to_world=stacked("cam_to_world"),
        ground_pose=stacked("ground_pose"),
        altitude=stacked("altitude"),
        boxes=[s.boxes for s in samples],
        labels=[s.labels for s in samples],
        num_views_visible=[s.num_views_visible for s in samples],
        sample_token=[s.sample_token for s in samples],
        scene_token=[s.scene_token for s in samples],
        timestamp_us=[s.timestamp_us for s in samples],
        box_instance=box_instances if len(box_instances) == len(samples) else None,
        segmentation=_stack_targets([s.segmentation for s in samples]),
        prediction=_stack_targets([s.prediction for s in samples]),
        past=_stack_targets([s.past for s in samples]),
    )
