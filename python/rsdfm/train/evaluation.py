"""Batched evaluation: every UAV an ego in turn, with and without its peers' messages, on every task.

GT of an ego: for detection, the boxes seen by at least one UAV (``num_views_visible ≥ 1``), in the ego's
ground frame, inside its long-range grid; for segmentation and prediction, the loader's instance maps
(:mod:`rsdfm.train.targets`). The same GT serves both methods, so their difference is what collaboration
adds. What a method predicted is its outputs decoded by the model's post-processor
(:mod:`rsdfm.models.postprocess`), as a live agent decodes them. Each task is scored in the long range
(the full grid) and the short range (its central window, ``grid.short_range``): detection by
:mod:`rsdfm.metrics.detection`, segmentation by :class:`~rsdfm.metrics.segmentation.SegmentationMetric`
(IoU, PQ, SQ, RQ), prediction by :class:`~rsdfm.metrics.prediction.PredictionMetric` (IoU, VPQ over the
present and future keyframes, those past the scene's end left out).
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import torch
from torch import Tensor

from rsdfm.config import RunConfig
from rsdfm.data import Batch
from rsdfm.data.config import CLASSES
from rsdfm.data.ground_truth import ego_ground_truth
from rsdfm.metrics.detection import EgoFrame, binned_record, detection_scores, frame_matches, pooled_matches
from rsdfm.metrics.prediction import PredictionMetric
from rsdfm.metrics.segmentation import PooledMetric, SegmentationMetric
from rsdfm.models import MODES, RSDFM
from rsdfm.models.exchange import CrateExchange
from rsdfm.models.postprocess import DecodedOutputs
from rsdfm.train.targets import ego_prediction_targets, ego_segmentation_targets

SCOPES = ("long", "short")

#: Runs a batch over its exchange in both modes and decodes every ego's outputs: mode → per ego (b·N + i).
RunModes = Callable[[Batch, CrateExchange], dict[str, list[DecodedOutputs]]]


def frame_inputs(batch: Batch) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """The camera inputs of a collated batch: images, intrinsics, cam_to_world, ground_pose."""
    return batch.images, batch.intrinsics, batch.cam_to_world, batch.ground_pose


def decoded_modes(model: RSDFM, batch: Batch, exchange: CrateExchange) -> dict[str, list[DecodedOutputs]]:
    """The :data:`RunModes` of a model's own collaboration: its forward pass in both modes, decoded."""
    outputs = model(*frame_inputs(batch), modes=MODES, exchange=exchange, past=batch.past)
    return {mode: model.decode(maps) for mode, maps in outputs.items()}


class TaskScores:
    """The segmentation and prediction accumulators of one mode, both ranges each (fed full-grid maps;
    the short range crops them with ``grid.short_range``)."""

    def __init__(self, config: RunConfig) -> None:
        classes = config.data.segmentation_classes
        crops = {"long": None, "short": config.grid.short_range}
        tasks = config.model.tasks
        self.seg: dict[str, PooledMetric] = (
            {scope: SegmentationMetric(classes, crop) for scope, crop in crops.items()}
            if "seg" in tasks
            else {}
        )
        # Prediction is foreground / background: the segmentation classes together.
        foreground = (" + ".join(classes),)
        self.pred: dict[str, PooledMetric] = (
            {scope: PredictionMetric(foreground, crop) for scope, crop in crops.items()}
            if "pred" in tasks
            else {}
        )

    def add_segmentation(
        self, egos: list[DecodedOutputs], gt: dict[str, Tensor], scenes: list[str] | None = None
    ) -> None:
        """One batch: every ego's predicted instances and semantic classes against the GT (``scenes``: each
        ego's scene, whose counts are also kept apart)."""
        pred_instance = np.stack([ego.instances for ego in egos if ego.instances is not None])
        pred_semantic = np.stack([ego.semantic for ego in egos if ego.semantic is not None])
        for metric in self.seg.values():
            metric.update(
                pred_instance, gt["instance"].numpy(), pred_semantic, gt["semantic"].numpy(), scenes=scenes
            )

    def add_prediction(
        self, egos: list[DecodedOutputs], gt: dict[str, Tensor], scenes: list[str] | None = None
    ) -> None:
        """One batch: every ego's propagated instances ``[F + 1, Y, X]`` and predicted foreground (the
        instance head's at the present, the prediction head's at the future keyframes) against the GT
        sequences. Keyframes past the scene's end are void: they count for nothing."""
        future = np.stack([ego.future_instances for ego in egos if ego.future_instances is not None])
        foreground = np.stack([ego.future_foreground for ego in egos if ego.future_foreground is not None])
        void = ~gt["valid"][:, :, None, None].expand_as(gt["instance"])
        for metric in self.pred.values():
            metric.update(
                future,
                gt["instance"].numpy(),
                foreground,
                gt["segmentation"].numpy(),
                void.numpy(),
                scenes=scenes,
            )

    def results(self, scope: str) -> dict[str, Any]:
        """``{"seg": {...}, "pred": {...}}`` of one range, for the tasks evaluated."""
        found = {"seg": self.seg, "pred": self.pred}
        return {task: metrics[scope].compute() for task, metrics in found.items() if metrics}

    def scene_counts(self, scope: str) -> dict[str, dict[str, dict[str, list[float]]]]:
        """``{scene: {"seg" | "pred": PanopticCounts.to_dict()}}`` of one range, for the tasks evaluated."""
        found = {"seg": self.seg, "pred": self.pred}
        by_scene: dict[str, dict[str, dict[str, list[float]]]] = {}
        for task, metrics in found.items():
            for scene, counts in metrics[scope].scene_counts.items() if metrics else ():
                by_scene.setdefault(scene, {})[task] = counts.to_dict()
        return by_scene


@torch.no_grad()
def evaluate(
    model: RSDFM,
    loader: Any,
    config: RunConfig,
    progress: bool = True,
    max_batches: int | None = None,
    exchange_of: Callable[[Batch], CrateExchange] | None = None,
    run_modes: RunModes | None = None,
    per_scene: bool = False,
) -> dict[str, Any]:
    """Metrics of ``no_collab`` and ``rsdfm`` over a loader of collated batches (the eval JSON shape):
    ``methods.<mode>.<long|short>`` holds the detection metrics and, for the model's tasks, ``seg``
    (IoU, PQ, SQ, RQ) and ``pred`` (IoU, VPQ), fractions in [0, 1].

    ``exchange_of`` makes each batch's exchange (None: an ideal link, ``CrateExchange(batch.altitude)``);
    `rsdfm robustness` passes one with faults or earlier keyframes' messages. ``run_modes`` runs each batch
    in both modes and decodes it (None: the model's own collaboration, :func:`decoded_modes`; late
    collaboration, :class:`~rsdfm.baselines.late.LateCollaboration`, merges what the models decoded
    alone). ``per_scene``: also ``per_scene.<mode>.<long|short>.<scene>``, each scene's metric state
    (:func:`scene_records`), from which :mod:`rsdfm.benchmark.statistics` recomputes the pooled metrics
    over a resampled set of scenes."""
    from tqdm import tqdm

    was_training = model.training
    model.eval()
    device = next(model.parameters()).device
    tasks = config.model.tasks
    frames: dict[str, list[EgoFrame]] = {mode: [] for mode in MODES}
    frame_scenes: list[str] = []  # the scene of each ego frame, as frames[mode]
    scores = {mode: TaskScores(config) for mode in MODES}
    message_bytes: list[int] = []
    link_bytes, links = 0, 0  # every byte on every directed link, rounds and handshakes included
    ratios: list[float] = []
    full_bev_floats = config.model.channels * model.grid.height * model.grid.width
    total = len(loader) if max_batches is None else min(max_batches, len(loader))
    for k, batch in enumerate(tqdm(loader, total=total, desc="eval", disable=not progress, leave=False)):
        if max_batches is not None and k >= max_batches:
            break
        exchange = CrateExchange(batch.altitude) if exchange_of is None else exchange_of(batch)
        inputs = batch.to(device)  # the GT below is read from the host batch
        decoded = decoded_modes(model, inputs, exchange) if run_modes is None else run_modes(inputs, exchange)
        message_bytes += exchange.message_bytes
        link_bytes, links = link_bytes + int(exchange.link_bytes.sum()), links + exchange.links
        if exchange.message_bytes:
            ratios.append(exchange.floats_per_message / full_bev_floats)
        gt_boxes, gt_labels = ego_ground_truth(batch, model.grid)
        seg_gt = ego_segmentation_targets(batch) if "seg" in tasks else {}
        pred_gt = ego_prediction_targets(batch, config.data.past_frames) if "pred" in tasks else {}
        scenes = [scene for scene in batch.scene_token for _ in range(batch.images.shape[1])]  # b·N + i
        frame_scenes += scenes
        for mode in MODES:
            egos = decoded[mode]
            for ego, boxes, labels in zip(egos, gt_boxes, gt_labels, strict=True):
                frames[mode].append(
                    EgoFrame(ego.boxes, ego.scores, ego.labels, boxes.double().numpy(), labels.numpy())
                )
            if "seg" in tasks:
                scores[mode].add_segmentation(egos, seg_gt, scenes)
            if "pred" in tasks:
                scores[mode].add_prediction(egos, pred_gt, scenes)
    model.train(was_training)
    grid = config.grid
    half_extents = {"long": grid.half_extent, "short": grid.short_half_extent}
    matches = {
        (mode, scope): frame_matches(frames[mode], CLASSES, half_extents[scope])
        for mode in MODES
        for scope in SCOPES
    }
    methods = {
        mode: {
            scope: {**detection_scores(pooled_matches(matches[mode, scope])), **scores[mode].results(scope)}
            for scope in SCOPES
        }
        for mode in MODES
    }
    records = (
        {
            "per_scene": {
                mode: {
                    scope: scene_records(matches[mode, scope], frame_scenes, scores[mode].scene_counts(scope))
                    for scope in SCOPES
                }
                for mode in MODES
            }
        }
        if per_scene
        else {}
    )
    return {
        "methods": methods,
        "transmission_ratio": statistics.fmean(ratios) if ratios else None,
        "wire_bytes_per_message": statistics.fmean(message_bytes) if message_bytes else None,
        # Mean bytes one sender puts on one link per frame (= the above for one message per frame).
        "bytes_per_message": link_bytes / links if links else None,
        "full_bev_fp32_bytes": 4 * full_bev_floats,
        "num_ego_frames": len(frames["rsdfm"]),
        **records,
    }


def scene_records(
    matches: list[dict[str, Any]], frame_scenes: list[str], counts: dict[str, dict[str, Any]]
) -> dict[str, dict[str, Any]]:
    """``{scene: {"det": {class: binned_record}, "seg": counts, "pred": counts}}``: the detection matches
    of each scene's ego frames ``matches`` (per frame, ``frame_scenes`` their scenes) pooled, beside its
    panoptic ``counts`` (:meth:`TaskScores.scene_counts`)."""
    by_scene: dict[str, list[dict[str, Any]]] = {}
    for frame, scene in zip(matches, frame_scenes, strict=True):
        by_scene.setdefault(scene, []).append(frame)
    return {
        scene: {
            "det": {name: binned_record(m) for name, m in pooled_matches(frames).items()},
            **counts.get(scene, {}),
        }
        for scene, frames in by_scene.items()
    }


@torch.no_grad()
def time_inference(model: RSDFM, batch: Batch, repeats: int = 5) -> dict[str, float]:
    """Median seconds for one frame of every UAV (encode, compress, crate exchange, fuse, heads, decode).

    Uses the first frame of ``batch``; the first run warms up and is not counted. A live ego computes
    each keyframe's fused BEV once and keeps it for its prediction, so the past keyframes are not run
    again: their place is taken by the present (the prediction head's warp and work are the same).
    """
    was_training = model.training
    model.eval()
    batch = batch.to(next(model.parameters()).device)
    inputs = tuple(t[:1] for t in frame_inputs(batch))
    altitude = batch.altitude[:1]
    timings: dict[str, list[float]] = {mode: [] for mode in MODES}
    for run in range(repeats + 1):
        for mode in MODES:
            start = time.perf_counter()
            heads = model(*inputs, modes=(mode,), exchange=CrateExchange(altitude))
            model.decode(heads[mode])  # every decoding a live ego runs
            if run:
                timings[mode].append(time.perf_counter() - start)
    model.train(was_training)
    return {
        "uavs": int(inputs[0].shape[1]),
        "threads": torch.get_num_threads(),
        **{f"{mode}_seconds_per_frame": statistics.median(values) for mode, values in timings.items()},
    }


# The columns of the printed table per task (the paper's Tables I–III) and the width of each.
TABLE_COLUMNS: dict[str, tuple[str, ...]] = {
    "det": ("mAP", "mATE", "mASE", "mAOE"),
    "seg": ("IoU", "PQ", "SQ", "RQ"),
    "pred": ("IoU", "VPQ"),
}
TASK_TITLES = {"det": "detection", "seg": "segmentation", "pred": "prediction"}


def format_table(result: dict[str, Any]) -> str:
    """A human table of the eval JSON: one row per method and scope, the tasks side by side."""
    first = next(iter(next(iter(result["methods"].values())).values()))
    tasks = ["det", *(task for task in ("seg", "pred") if task in first)]
    groups = [" ".join(f"{name:>7}" for name in TABLE_COLUMNS[task]) for task in tasks]
    titles = "   ".join(
        f"{TASK_TITLES[task]:^{len(group)}}" for task, group in zip(tasks, groups, strict=True)
    )
    lines = [f"{'':<17} {titles}", f"{'method':<10} {'scope':<6} {'   '.join(groups)}"]
    for mode, scopes in result["methods"].items():
        for scope, metrics in scopes.items():
            cells = []
            for task in tasks:
                values = metrics if task == "det" else metrics[task]
                cells.append(
                    " ".join(
                        f"{values[k]:7.4f}" if values[k] is not None else f"{'n/a':>7}"
                        for k in TABLE_COLUMNS[task]
                    )
                )
            lines.append(f"{mode:<10} {scope:<6} {'   '.join(cells)}")
            if metrics["excluded_classes"]:
                lines.append(f"{'':<17} (no GT, excluded: {', '.join(metrics['excluded_classes'])})")
    if result.get("transmission_ratio") is not None:
        lines.append(
            f"transmission ratio {result['transmission_ratio']:.3f} of the fp32 BEV floats; "
            f"{result['wire_bytes_per_message']:.0f} wire bytes per message "
            f"(full fp32 BEV: {result['full_bev_fp32_bytes']} bytes)"
        )
    return "\n".join(lines)
