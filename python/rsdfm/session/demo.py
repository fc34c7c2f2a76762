"""`rsdfm demo`: a recorded 5-UAV session on the committed tiny dataset with the shipped checkpoint.

Writes into the output directory: ``session.mcap`` (open it in Foxglove), ``detections.json``,
``metrics.json`` and, unless turned off, one PNG per frame under ``figures/``.
"""

from __future__ import annotations

import os
import statistics
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from rsdfm.config import RunConfig
from rsdfm.data.config import CLASSES
from rsdfm.errors import InputError
from rsdfm.files import write_json
from rsdfm.session.config import SessionConfig, resolve_path
from rsdfm.session.link import FUSED
from rsdfm.session.runner import MODES, SessionResult

if TYPE_CHECKING:
    from rsdfm.deploy.live import LiveView


def task_scores(
    result: SessionResult, uav: int | None, mode: str, segmentation_classes: tuple[str, ...]
) -> dict[str, dict[str, float]]:
    """Long-range ``seg`` (IoU, PQ, SQ, RQ) and ``pred`` (IoU, VPQ) of one UAV (every UAV with ``None``)
    in one mode, as `rsdfm eval` computes them, for the tasks the session's model has (none: ``{}``)."""
    from rsdfm.metrics.prediction import PredictionMetric
    from rsdfm.metrics.segmentation import SegmentationMetric

    if result.frames[0].instance_truth is None:
        return {}
    seg = SegmentationMetric(segmentation_classes)
    # Prediction is foreground / background: the segmentation classes together.
    pred = PredictionMetric((" + ".join(segmentation_classes),))
    predicts = False
    for frame in result.frames:
        truths = frame.instance_truth or {}
        for uav_id, modes in frame.perceptions.items():
            if uav is not None and uav_id != uav:
                continue
            found, truth = modes[mode], truths[uav_id]
            # Instance truth is drawn for a model with a segmentation head: its perceptions have maps.
            assert found.instances is not None and found.semantic is not None
            seg.update(
                found.instances[None], truth.instances[None], found.semantic[None], truth.semantic[None]
            )
            if found.future_instances is not None and truth.future_instances is not None:
                # Drawn with the future instances.
                assert found.future_foreground is not None and truth.future_valid is not None
                predicts = True
                void = np.broadcast_to(~truth.future_valid[:, None, None], truth.future_instances.shape)
                pred.update(
                    found.future_instances[None],
                    truth.future_instances[None],
                    found.future_foreground[None],
                    (truth.future_instances[None] > 0).astype(np.int64),
                    void[None],
                )
    return {"seg": seg.compute()} | ({"pred": pred.compute()} if predicts else {})


def session_metrics(
    result: SessionResult,
    classes: tuple[str, ...],
    half_extents: dict[str, float],
    full_bev_fp32_bytes: int,
    segmentation_classes: tuple[str, ...],
) -> dict[str, Any]:
    """Per UAV and over all egos: mAP & TP errors of both modes in each scope, with the model's tasks the
    long range's ``seg`` and ``pred`` scores, and the traffic. A UAV counts in the frames it perceived (a
    swarm's UAV that died is missing from the later ones)."""
    from rsdfm.metrics.detection import evaluate_detections

    uavs = sorted({uav for frame in result.frames for uav in frame.perceptions})

    def metrics_of(uav: int | None) -> dict[str, Any]:
        metrics = {
            mode: {
                scope: evaluate_detections(result.ego_frames(uav, mode), classes, half_extent)
                for scope, half_extent in half_extents.items()
            }
            for mode in MODES
        }
        for mode in MODES:
            metrics[mode]["long"] |= task_scores(result, uav, mode, segmentation_classes)
        return metrics

    per_uav = {}
    for uav in uavs:
        frames = [frame for frame in result.frames if uav in frame.perceptions]
        sent = [frame.bytes_sent[uav] for frame in frames]
        received = [sum(status in FUSED for status in frame.deliveries[uav].values()) for frame in frames]
        per_uav[str(uav)] = {
            **metrics_of(uav),
            "bytes_sent_per_frame": statistics.fmean(sent),
            "ratio_to_fp32_full_bev": statistics.fmean(sent) / full_bev_fp32_bytes,
            "peer_messages_fused_per_frame": statistics.fmean(received),
        }
    return {"uavs": per_uav, "all": metrics_of(None), "full_bev_fp32_bytes": full_bev_fp32_bytes}


# The long-range score per task in the printed summary (as ``rsdfm train`` logs them).
SUMMARY_SCORES = (("det", "mAP"), ("seg", "PQ"), ("pred", "VPQ"))


def metrics_table(metrics: dict[str, Any]) -> str:
    """The printed summary: one row per UAV and one over all egos, the long-range score of every task the
    model has (mAP, PQ, VPQ) without → with collaboration, and the traffic."""
    long_range = metrics["all"]["rsdfm"]["long"]
    scores = [(task, name) for task, name in SUMMARY_SCORES if task == "det" or task in long_range]

    def fmt(value: float | None) -> str:
        return "  n/a" if value is None else f"{value:.3f}"

    def score(row: dict[str, Any], mode: str, task: str, name: str) -> float | None:
        values = row[mode]["long"]
        return (values if task == "det" else values[task])[name]

    # Each column two spaces wider than its title, the title and its values flush right.
    titles = [f"{name} (alone → RS-DFM)" for _, name in scores]
    widths = [len(title) + 2 for title in titles]

    def cells(row: dict[str, Any]) -> str:
        pairs = [f"{fmt(score(row, 'no_collab', *key))} → {fmt(score(row, 'rsdfm', *key))}" for key in scores]
        return "".join(f"{pair:>{width}}" for pair, width in zip(pairs, widths, strict=True))

    header = "".join(f"{title:>{width}}" for title, width in zip(titles, widths, strict=True))
    lines = [f"{'UAV':<6}{header}{'bytes/frame':>13}{'ratio':>8}{'peers':>7}"]
    for uav, row in metrics["uavs"].items():
        lines.append(
            f"{'UAV' + uav:<6}{cells(row)}{row['bytes_sent_per_frame']:>13.0f}"
            f"{row['ratio_to_fp32_full_bev']:>8.4f}{row['peer_messages_fused_per_frame']:>7.1f}"
        )
    lines.append(f"{'all':<6}{cells(metrics['all'])}")
    return "\n".join(lines)


def run_demo(
    config: SessionConfig,
    out_dir: Path,
    frames: int | None = None,
    progress: bool = True,
    figures: bool = True,
    live: LiveView | None = None,
) -> dict[str, Path]:
    """Play the configured session and write every output (figures optional); returns the paths written.
    ``live``: a view that serves every recorded message as it is written."""
    from tqdm import tqdm

    from rsdfm.data import make_dataset
    from rsdfm.files import file_sha256
    from rsdfm.models.message import uav_ids
    from rsdfm.runtime import set_threads
    from rsdfm.session.agent import load_network
    from rsdfm.session.link import InProcessLink
    from rsdfm.session.recording import SessionRecorder
    from rsdfm.session.runner import camera_image, run_session

    if frames is not None:
        config = config.replace(frames=frames)
    checkpoint = resolve_path(config.checkpoint)
    network = load_network(config, checkpoint)
    run_config = network.config
    set_threads(run_config.train.num_threads)
    dataset = make_dataset(run_config, resolve_path(config.data), config.split)
    indices = scene_indices(dataset, config)
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = {
        "recording": out_dir / "session.mcap",
        "detections": out_dir / "detections.json",
        "metrics": out_dir / "metrics.json",
    }
    figure = None
    if figures:
        from rsdfm.session.figures import SessionFigure, uav_views

        paths["figures"] = out_dir / "figures"
        figure = SessionFigure(network.grid, run_config.model.head.display_score_threshold)
    samples = [dataset[i] for i in indices]
    link = InProcessLink(uav_ids(samples[0].images.shape[0]), config.link)
    bar = tqdm(total=len(samples), desc="session", unit="frame", disable=not progress)

    def on_frame(frame: Any) -> None:
        if figure is not None:
            sample = samples[frame.seq]
            images = {
                uav: camera_image(sample.images[view]) for view, uav in enumerate(sorted(frame.perceptions))
            }
            figure.write(
                f"frame {frame.seq} ({frame.sample_token})",
                uav_views(frame, images),
                paths["figures"] / f"frame_{frame.seq:03d}.png",
            )
        bar.update()

    started = time.perf_counter()
    # The checkpoint is recorded as configured (e.g. relative to the package), so a replay in another
    # checkout or installation resolves it too; its SHA-256 pins the exact weights.
    recording_tmp = paths["recording"].with_suffix(".mcap.partial")
    with SessionRecorder(
        recording_tmp, config.to_dict(), Path(config.checkpoint), file_sha256(checkpoint), live=live
    ) as recorder:
        result = run_session(
            network,
            samples,
            link,
            recorder,
            quant=config.quant,
            zstd_level=config.zstd_level,
            on_frame=on_frame,
        )
    # A finished session replaces the previous one only once complete; a killed one stays .partial.
    os.replace(recording_tmp, paths["recording"])
    bar.close()
    metrics = metrics_document(result, run_config, config, time.perf_counter() - started)
    write_json(paths["detections"], result.detections_json(), indent=1)
    write_json(paths["metrics"], metrics, indent=1)
    return paths


def metrics_document(
    result: SessionResult, run_config: RunConfig, session: SessionConfig, seconds: float
) -> dict[str, Any]:
    """``metrics.json`` of a session (in-process or a swarm's): :func:`session_metrics` on the run's grid
    and classes, the seconds it took, its number of frames and its config."""
    grid = run_config.grid
    long_grid = grid.long_grid
    metrics = session_metrics(
        result,
        CLASSES,
        {"long": grid.half_extent, "short": grid.short_half_extent},
        4 * run_config.model.channels * long_grid.height * long_grid.width,
        run_config.data.segmentation_classes,
    )
    return metrics | {"seconds": seconds, "frames": len(result.frames), "session": session.to_dict()}


def scene_indices(dataset: Any, config: SessionConfig) -> list[int]:
    names = [scene.name for scene in dataset.scenes]
    if not names:
        raise InputError(f"split {config.split!r} of {config.data} has no scenes")
    scene = config.scene or names[0]
    if scene not in names:
        raise InputError(f"scene {scene!r} is not in split {config.split!r} of {config.data} (have {names})")
    chosen = names.index(scene)
    indices = [k for k, (s, _) in enumerate(dataset.index) if s == chosen]
    return indices[: config.frames]
