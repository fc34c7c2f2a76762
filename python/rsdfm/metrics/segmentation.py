"""BEV instance segmentation metrics as FIERY counts them (paper §Evaluation Metrics): IoU, PQ, SQ, RQ.

Inputs are integer maps ``[..., Y, X]`` in an ego's ground frame, every leading index one frame of one ego:

- instance maps: 0 background, ``k > 0`` an instance id (ids need not be contiguous);
- semantic maps (optional): 0 background, ``c ≥ 1`` the class ``classes[c − 1]`` (the convention of
  :mod:`rsdfm.data.targets`). Without them every instance cell is class 1, as FIERY's vehicles-only
  ``PanopticMetric`` derives it from ``instance > 0``. An instance's class is the most frequent class over its
  cells (the lowest on a tie); an instance cell must not be background;
- a void mask (optional): cells left out of every count, FIERY's unlabelled ("void") pixels. An instance
  with no cell outside it is not counted at all.

Counting, per class, over every frame and ego first and divided once at the end (FIERY's
``IntersectionOverUnion`` and ``PanopticMetric``):

- IoU: pixel intersection over union of the class in the semantic maps.
- A predicted and a GT instance match when they have the same class and IoU > 0.5 (strictly; so no two
  matches share an instance and no Hungarian step is needed). Matches are true positives (TP, their IoU
  summed), unmatched GT instances false negatives (FN), unmatched predictions false positives (FP).
- ``PQ = ΣIoU / (TP + FP/2 + FN/2)``, ``SQ = ΣIoU / TP``, ``RQ = TP / (TP + FP/2 + FN/2)``.
- A ratio with nothing to count (zero denominator) is 0, as FIERY reports it (its ``absent_score`` and the
  denominators it clamps to 1 give exactly this); the pooled counts stay available in ``counts``.

Background is not a class of the result. :meth:`SegmentationMetric.compute` reports the mean over the
configured classes (with the default single class, that class). The short range is the central half of the
grid: give an accumulator ``crop=central_half`` and feed it the same full-grid maps.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np

Crop = Callable[[np.ndarray], np.ndarray]


def central_half(maps: np.ndarray) -> np.ndarray:
    """The short-range window ``[..., Y', X']`` of long-range maps ``[..., Y, X]``: the central half of
    each side (a view).

    Rows ``round(Y/4)`` to ``round(Y/4) + round(Y/2)`` (exclusive), columns likewise: the cells of
    ``DataConfig.short_range`` whenever the short half-extent is half the long one, as in every shipped
    config, and the window in which detection's short scope keeps box centres.
    """
    height, width = maps.shape[-2:]
    row0, col0 = round(height / 4), round(width / 4)
    return maps[..., row0 : row0 + round(height / 2), col0 : col0 + round(width / 2)]


@dataclass(frozen=True)
class LabelledMaps:
    """A prediction and its GT as ``[N, *frame]`` arrays (``frame`` = ``(Y, X)`` or ``(T, Y, X)``).

    Semantic maps are filled in from the instances where none were given; ``void`` is boolean.
    """

    pred_instance: np.ndarray
    gt_instance: np.ndarray
    pred_semantic: np.ndarray
    gt_semantic: np.ndarray
    void: np.ndarray

    @classmethod
    def of(
        cls,
        pred_instance: np.ndarray,
        gt_instance: np.ndarray,
        pred_semantic: np.ndarray | None,
        gt_semantic: np.ndarray | None,
        void: np.ndarray | None,
        *,
        n_classes: int,
        frame_dims: int,
        crop: Crop | None,
    ) -> LabelledMaps:
        """Validated, cropped maps ``[..., *frame]`` flattened to ``[N, *frame]``.

        Raises:
            ValueError: shapes differ or have fewer than ``frame_dims`` dimensions, a map is not integer
                (void: not boolean), an id is negative or a class is outside ``0..n_classes``.
        """
        pred_instance, gt_instance = np.asarray(pred_instance), np.asarray(gt_instance)
        maps = {
            "pred_instance": pred_instance,
            "gt_instance": gt_instance,
            "pred_semantic": (pred_instance > 0).astype(np.int64) if pred_semantic is None else pred_semantic,
            "gt_semantic": (gt_instance > 0).astype(np.int64) if gt_semantic is None else gt_semantic,
            "void": np.zeros(gt_instance.shape, bool) if void is None else void,
        }
        maps = {name: np.asarray(m) for name, m in maps.items()}
        shape = gt_instance.shape
        if len(shape) < frame_dims:
            raise ValueError(f"maps need at least {frame_dims} dimensions, got shape {shape}")
        for name, m in maps.items():
            if m.shape != shape:
                raise ValueError(f"{name} has shape {m.shape}, gt_instance {shape}")
            kind, wanted = ("boolean", np.bool_) if name == "void" else ("integer", np.integer)
            if not np.issubdtype(m.dtype, wanted):
                raise ValueError(f"{name} must be {kind}, got {m.dtype}")
        for name in ("pred_instance", "gt_instance"):
            if maps[name].size and maps[name].min() < 0:
                raise ValueError(f"{name} has negative ids")
        for name in ("pred_semantic", "gt_semantic"):
            m = maps[name]
            if m.size and (m.min() < 0 or m.max() > n_classes):
                raise ValueError(f"{name} has classes outside 0..{n_classes}")
        maps = {name: m if name == "void" else m.astype(np.int64, copy=False) for name, m in maps.items()}
        if crop is not None:
            maps = {name: crop(m) for name, m in maps.items()}
        frame = maps["gt_instance"].shape[-frame_dims:]
        return cls(**{name: m.reshape(-1, *frame) for name, m in maps.items()})

    def cells(self, index: int | tuple[int, ...]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """``(pred_instance, gt_instance, pred_semantic, gt_semantic)`` ``[P]`` of one frame's non-void
        cells."""
        keep = ~self.void[index]
        return (
            self.pred_instance[index][keep],
            self.gt_instance[index][keep],
            self.pred_semantic[index][keep],
            self.gt_semantic[index][keep],
        )


def semantic_overlap(
    pred_semantic: np.ndarray, gt_semantic: np.ndarray, n_classes: int
) -> tuple[np.ndarray, np.ndarray]:
    """Cell intersection and union ``[C]`` of each class ``1..C`` in two class maps ``[P]``."""
    classes = np.arange(1, n_classes + 1)[:, None]
    pred, gt = pred_semantic[None, :] == classes, gt_semantic[None, :] == classes
    return (pred & gt).sum(axis=1), (pred | gt).sum(axis=1)


def instance_classes(index: np.ndarray, semantic: np.ndarray, n_ids: int, n_classes: int) -> np.ndarray:
    """Class index (0-based) ``[n_ids]`` of the segments ``index`` ``[P]`` labels: the most frequent class of
    ``semantic`` ``[P]`` over each segment's cells, the lowest on a tie. Segment 0 is the background, whose
    cells may have any class.

    Raises:
        ValueError: a cell of an instance (segment > 0) is background in ``semantic``.
    """
    votes = np.bincount(index * (n_classes + 1) + semantic, minlength=n_ids * (n_classes + 1))
    votes = votes.reshape(n_ids, n_classes + 1)
    if votes[1:, 0].any():
        raise ValueError("an instance cell is background in the semantic map")
    return votes[:, 1:].argmax(axis=1)


@dataclass(frozen=True)
class FrameMatching:
    """The instances of one frame: matched pairs, and the classes (0-based) of the unmatched ones."""

    matches: list[tuple[int, int, int, float]]  # (gt id, pred id, class, IoU)
    missed: np.ndarray  # [FN] classes of the GT instances without a match
    spurious: np.ndarray  # [FP] classes of the predicted instances without a match


def compact_ids(instance: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(ids, index)``: the sorted ids ``[n]`` of an instance map ``[P]``, ``ids[0] = 0`` (background) even
    where no cell is background, and each cell's index ``[P]`` into them."""
    ids, index = np.unique(np.concatenate(([0], instance)), return_inverse=True)
    return ids, index[1:]


def match_instances(
    pred_instance: np.ndarray,
    gt_instance: np.ndarray,
    pred_semantic: np.ndarray,
    gt_semantic: np.ndarray,
    n_classes: int,
) -> FrameMatching:
    """FIERY's matching of one frame's cells ``[P]`` (void removed): same class and IoU > 0.5.

    The intersections of every (GT, prediction) pair come from one bincount over the paired compact ids.
    """
    gt_ids, gt_index = compact_ids(gt_instance)
    pred_ids, pred_index = compact_ids(pred_instance)
    n_gt, n_pred = len(gt_ids), len(pred_ids)
    gt_class = instance_classes(gt_index, gt_semantic, n_gt, n_classes)
    pred_class = instance_classes(pred_index, pred_semantic, n_pred, n_classes)
    intersection = np.bincount(gt_index * n_pred + pred_index, minlength=n_gt * n_pred).reshape(n_gt, n_pred)
    union = intersection.sum(axis=1)[:, None] + intersection.sum(axis=0)[None, :] - intersection
    matched = (2 * intersection > union) & (gt_class[:, None] == pred_class[None, :])
    matched[0, :] = matched[:, 0] = False  # background is no instance
    g, p = np.nonzero(matched)
    matches = [
        (int(gt_ids[i]), int(pred_ids[j]), int(gt_class[i]), float(intersection[i, j] / union[i, j]))
        for i, j in zip(g, p, strict=True)
    ]
    missed = np.setdiff1d(np.arange(1, n_gt), g)
    spurious = np.setdiff1d(np.arange(1, n_pred), p)
    return FrameMatching(matches, gt_class[missed], pred_class[spurious])


def ratio(numerator: np.ndarray, denominator: np.ndarray) -> np.ndarray:
    """``numerator / denominator`` elementwise, 0 where the denominator is 0 (FIERY's value then)."""
    numerator, denominator = np.asarray(numerator, float), np.asarray(denominator, float)
    return np.divide(numerator, denominator, out=np.zeros_like(numerator), where=denominator > 0)


@dataclass(frozen=True)
class FrameTally:
    """What one frame adds to :class:`PanopticCounts`: per-class ``[C]`` cell intersection/union and FP/FN
    counts, and the true positives as ``(class, IoU)`` in match order."""

    intersection: np.ndarray
    union: np.ndarray
    false_positive: np.ndarray
    false_negative: np.ndarray
    matched: list[tuple[int, float]]

    @classmethod
    def of(
        cls,
        cells: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray],
        n_classes: int,
        id_mapping: dict[int, int] | None = None,
    ) -> FrameTally:
        """The tally of one frame's non-void cells ``(pred_instance, gt_instance, pred_semantic,
        gt_semantic)``.

        With ``id_mapping`` (GT id → the predicted id it last matched, carried across the frames of one
        sequence and updated here), a match to a different predicted id than before is an ID switch: one FN
        and one FP instead of a TP (FIERY's ``temporally_consistent``).
        """
        pred_instance, gt_instance, pred_semantic, gt_semantic = cells
        intersection, union = semantic_overlap(pred_semantic, gt_semantic, n_classes)
        matching = match_instances(pred_instance, gt_instance, pred_semantic, gt_semantic, n_classes)
        false_negative = np.bincount(matching.missed, minlength=n_classes)
        false_positive = np.bincount(matching.spurious, minlength=n_classes)
        matched = []
        for gt_id, pred_id, c, iou in matching.matches:
            if id_mapping is not None and id_mapping.get(gt_id, pred_id) != pred_id:
                false_negative[c] += 1
                false_positive[c] += 1
            else:
                matched.append((c, iou))
            if id_mapping is not None:
                id_mapping[gt_id] = pred_id
        return cls(intersection, union, false_positive, false_negative, matched)


@dataclass
class PanopticCounts:
    """Per-class counts ``[C]`` pooled over frames: pixel intersection/union and instance TP/FP/FN/ΣIoU."""

    n_classes: int
    intersection: np.ndarray = field(init=False)
    union: np.ndarray = field(init=False)
    true_positive: np.ndarray = field(init=False)
    false_positive: np.ndarray = field(init=False)
    false_negative: np.ndarray = field(init=False)
    iou_sum: np.ndarray = field(init=False)

    def __post_init__(self) -> None:
        for name in ("intersection", "union", "true_positive", "false_positive", "false_negative"):
            setattr(self, name, np.zeros(self.n_classes, np.int64))
        self.iou_sum = np.zeros(self.n_classes)

    def add(self, tally: FrameTally) -> None:
        """Adds one frame's tally."""
        self.intersection += tally.intersection
        self.union += tally.union
        for cls, iou in tally.matched:  # one at a time, in match order: the same float sums however pooled
            self.true_positive[cls] += 1
            self.iou_sum[cls] += iou
        self.false_negative += tally.false_negative
        self.false_positive += tally.false_positive

    FIELDS: ClassVar[tuple[str, ...]] = (
        "intersection",
        "union",
        "true_positive",
        "false_positive",
        "false_negative",
        "iou_sum",
    )

    def to_dict(self) -> dict[str, list[float]]:
        """The counts as JSON lists ``[C]`` (the per-scene record of :mod:`rsdfm.benchmark.statistics`)."""
        return {name: getattr(self, name).tolist() for name in self.FIELDS}

    def scores(self) -> dict[str, np.ndarray]:
        """Per-class ``{"IoU", "PQ", "SQ", "RQ"}`` ``[C]`` from the pooled counts."""
        detections = self.true_positive + self.false_positive / 2 + self.false_negative / 2
        return {
            "IoU": ratio(self.intersection, self.union),
            "PQ": ratio(self.iou_sum, detections),
            "SQ": ratio(self.iou_sum, self.true_positive),
            "RQ": ratio(self.true_positive, detections),
        }


class PooledMetric(ABC):
    """An accumulator of :class:`PanopticCounts` over every frame it is given, divided once in ``compute``.

    Args:
        classes: class names; semantic label ``c`` is ``classes[c − 1]``.
        crop: applied to every map before counting, e.g. :func:`central_half` for the short range.
    """

    KEYS: ClassVar[dict[str, str]]  # reported key → key of PanopticCounts.scores
    FRAME_DIMS: ClassVar[int]  # trailing dimensions of one unit of input: (Y, X) or (T, Y, X)

    def __init__(self, classes: Sequence[str] = ("vehicle",), crop: Crop | None = None) -> None:
        self.classes = tuple(classes)
        self.crop = crop
        self.counts = PanopticCounts(len(self.classes))
        self.scene_counts: dict[str, PanopticCounts] = {}  # the same counts per scene, where given
        self._scenes: Sequence[str] | None = None  # the scene of each unit of the update being counted

    def update(
        self,
        pred_instance: np.ndarray,
        gt_instance: np.ndarray,
        pred_semantic: np.ndarray | None = None,
        gt_semantic: np.ndarray | None = None,
        void: np.ndarray | None = None,
        scenes: Sequence[str] | None = None,
    ) -> None:
        """Adds integer maps ``[..., *unit]`` (values as in the module docstring), every leading index one
        unit; ``void`` is a boolean mask of the same shape (cells not to count). ``scenes``: the scene of
        each unit (leading indices flattened), whose counts are also kept per scene in ``scene_counts``."""
        maps = LabelledMaps.of(
            pred_instance,
            gt_instance,
            pred_semantic,
            gt_semantic,
            void,
            n_classes=len(self.classes),
            frame_dims=self.FRAME_DIMS,
            crop=self.crop,
        )
        if scenes is not None and len(scenes) != len(maps.gt_instance):
            raise ValueError(f"{len(scenes)} scenes for {len(maps.gt_instance)} units")
        self._scenes = scenes
        self.count(maps)

    @abstractmethod
    def count(self, maps: LabelledMaps) -> None:
        """Adds the units of validated maps with :meth:`add_frame`."""

    def add_frame(
        self,
        unit: int,
        cells: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray],
        id_mapping: dict[int, int] | None = None,
    ) -> None:
        """Counts one frame of the ``unit``-th unit (:meth:`FrameTally.of`) into ``counts`` and its
        scene's."""
        tally = FrameTally.of(cells, len(self.classes), id_mapping)
        self.counts.add(tally)
        if self._scenes is not None:
            scene = self._scenes[unit]
            self.scene_counts.setdefault(scene, PanopticCounts(len(self.classes))).add(tally)

    def per_class(self) -> dict[str, dict[str, float]]:
        """``{class: {key: value}}`` from the pooled counts, fractions in [0, 1]."""
        scores = self.counts.scores()
        return {
            name: {key: float(scores[src][c]) for key, src in self.KEYS.items()}
            for c, name in enumerate(self.classes)
        }

    def compute(self) -> dict[str, float]:
        """``{key: value}``: the mean over classes of the pooled values, fractions in [0, 1]."""
        scores = self.counts.scores()
        return {key: float(scores[src].mean()) for key, src in self.KEYS.items()}


class SegmentationMetric(PooledMetric):
    """BEV instance segmentation over any number of frames and egos: ``{"IoU", "PQ", "SQ", "RQ"}``.

    ``update`` takes maps ``[..., Y, X]``, every leading index one frame of one ego.
    """

    KEYS: ClassVar[dict[str, str]] = {key: key for key in ("IoU", "PQ", "SQ", "RQ")}
    FRAME_DIMS = 2

    def count(self, maps: LabelledMaps) -> None:
        for frame in range(len(maps.gt_instance)):
            self.add_frame(frame, maps.cells(frame))
