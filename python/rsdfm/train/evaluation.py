"""Batched evaluation: every UAV an ego in turn, with and without its peers' messages.

GT of an ego: the boxes seen by at least one UAV (``num_views_visible ≥ 1``), in the ego's ground frame,
inside its long-range grid. The same GT serves both methods, so their difference is what collaboration
adds. Metrics follow :mod:`rsdfm.metrics.detection` in the long and short scopes.
"""

from __future__ import annotations

import statistics
import time
from typing import Any

import numpy as np
import torch
from torch import Tensor

from rsdfm.config import RunConfig
from rsdfm.data import Batch
from rsdfm.data.config import CLASSES
from rsdfm.data.ground_truth import ego_ground_truth
from rsdfm.metrics.detection import EgoFrame, evaluate_detections
from rsdfm.models import MODES, RSDFM
from rsdfm.models.exchange import CrateExchange


def frame_inputs(batch: Batch) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """The camera inputs of a collated batch: images, intrinsics, cam_to_world, ground_pose."""
    return batch.images, batch.intrinsics, batch.cam_to_world, batch.ground_pose


def _to_numpy(detection: dict[str, Tensor]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    return (
        detection["boxes"].detach().cpu().double().numpy(),
        detection["scores"].detach().cpu().double().numpy(),
        detection["labels"].detach().cpu().numpy(),
    )


@torch.no_grad()
def evaluate(
    model: RSDFM, loader: Any, config: RunConfig, progress: bool = True, max_batches: int | None = None
) -> dict[str, Any]:
    """Metrics of ``no_collab`` and ``rsdfm`` over a loader of collated batches (the eval JSON shape)."""
    from tqdm import tqdm

    was_training = model.training
    model.eval()
    frames: dict[str, list[EgoFrame]] = {mode: [] for mode in MODES}
    message_bytes: list[int] = []
    ratios: list[float] = []
    full_bev_floats = config.model.channels * model.grid.height * model.grid.width
    total = len(loader) if max_batches is None else min(max_batches, len(loader))
    for k, batch in enumerate(tqdm(loader, total=total, desc="eval", disable=not progress, leave=False)):
        if max_batches is not None and k >= max_batches:
            break
        exchange = CrateExchange(batch.altitude)
        heads = model(*frame_inputs(batch), modes=MODES, exchange=exchange)
        message_bytes += exchange.message_bytes
        if exchange.message_bytes:
            ratios.append(exchange.floats_per_message / full_bev_floats)
        gt_boxes, gt_labels = ego_ground_truth(batch, model.grid)
        for mode in MODES:
            detections = model.decode_detections(heads[mode])
            for det, boxes, labels in zip(detections, gt_boxes, gt_labels, strict=True):
                pred_boxes, scores, pred_labels = _to_numpy(det)
                frames[mode].append(
                    EgoFrame(pred_boxes, scores, pred_labels, boxes.double().numpy(), labels.numpy())
                )
    model.train(was_training)
    grid = config.grid
    methods = {
        mode: {
            "long": evaluate_detections(frames[mode], CLASSES, grid.half_extent),
            "short": evaluate_detections(frames[mode], CLASSES, grid.short_half_extent),
        }
        for mode in MODES
    }
    return {
        "methods": methods,
        "transmission_ratio": statistics.fmean(ratios) if ratios else None,
        "wire_bytes_per_message": statistics.fmean(message_bytes) if message_bytes else None,
        "full_bev_fp32_bytes": 4 * full_bev_floats,
        "num_ego_frames": len(frames["rsdfm"]),
    }


@torch.no_grad()
def time_inference(model: RSDFM, batch: Batch, repeats: int = 5) -> dict[str, float]:
    """Median seconds for one frame of every UAV (encode, compress, crate exchange, fuse, heads, decode).

    Uses the first frame of ``batch``; the first run warms up and is not counted.
    """
    was_training = model.training
    model.eval()
    inputs = tuple(t[:1] for t in frame_inputs(batch))
    altitude = batch.altitude[:1]
    timings: dict[str, list[float]] = {mode: [] for mode in MODES}
    for run in range(repeats + 1):
        for mode in MODES:
            start = time.perf_counter()
            heads = model(*inputs, modes=(mode,), exchange=CrateExchange(altitude))
            model.decode_detections(heads[mode])
            if run:
                timings[mode].append(time.perf_counter() - start)
    model.train(was_training)
    return {
        "uavs": int(inputs[0].shape[1]),
        "threads": torch.get_num_threads(),
        **{f"{mode}_seconds_per_frame": statistics.median(values) for mode, values in timings.items()},
    }


def format_table(result: dict[str, Any]) -> str:
    """A human table of the eval JSON: one row per method and scope."""
    lines = [f"{'method':<10} {'scope':<6} {'mAP':>7} {'mATE':>7} {'mASE':>7} {'mAOE':>7}"]
    for mode, scopes in result["methods"].items():
        for scope, metrics in scopes.items():
            cells = [
                f"{metrics[k]:7.4f}" if metrics[k] is not None else f"{'n/a':>7}"
                for k in ("mAP", "mATE", "mASE", "mAOE")
            ]
            lines.append(f"{mode:<10} {scope:<6} {' '.join(cells)}")
            if metrics["excluded_classes"]:
                lines.append(f"{'':<17} (no GT, excluded: {', '.join(metrics['excluded_classes'])})")
    if result.get("transmission_ratio") is not None:
        lines.append(
            f"transmission ratio {result['transmission_ratio']:.3f} of the fp32 BEV floats; "
            f"{result['wire_bytes_per_message']:.0f} wire bytes per message "
            f"(full fp32 BEV: {result['full_bev_fp32_bytes']} bytes)"
        )
    return "\n".join(lines)
