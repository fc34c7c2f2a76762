"""Figures of a session in the spirit of the paper's visualisations: one row per UAV with its camera
image, its ego-only BEV detections and its collaborative BEV detections over the ground truth."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from rsdfm.geometry import BevGrid, box_corners_xy
from rsdfm.session.agent import Perception

GT_EDGE = "#2ca02c"
PREDICTION_EDGE = "#d62728"


def _ground_corners(boxes: np.ndarray) -> np.ndarray:
    """``[K, 9]`` boxes (x, y, z, w, l, h, yaw, …) → ``[K, 4, 2]`` ground-plane corners."""
    return box_corners_xy(boxes[:, :2], boxes[:, 4], boxes[:, 3], boxes[:, 6])


def _draw_bev(axis, grid: BevGrid, perception: Perception, gt_boxes: np.ndarray, min_score: float) -> None:
    from matplotlib.patches import Polygon

    axis.imshow(
        perception.heatmap,
        origin="lower",  # display only: row 0 is y_min, so y grows upwards as in the ground frame
        extent=(grid.x_min, grid.x_max, grid.y_min, grid.y_max),
        cmap="Greys",
        vmin=0.0,
        vmax=1.0,
        alpha=0.6,
    )
    for corners in _ground_corners(gt_boxes):
        axis.add_patch(Polygon(corners, closed=True, fill=False, edgecolor=GT_EDGE, linewidth=0.9))
    shown = perception.scores >= min_score
    for corners in _ground_corners(perception.boxes[shown]):
        axis.add_patch(Polygon(corners, closed=True, fill=False, edgecolor=PREDICTION_EDGE, linewidth=0.9))
    axis.plot([0.0], [0.0], marker=(3, 0, -90), color="#1f77b4", markersize=8)  # the UAV, heading +x
    axis.set_xlim(grid.x_min, grid.x_max)
    axis.set_ylim(grid.y_min, grid.y_max)
    axis.set_aspect("equal")
    axis.tick_params(labelsize=6)


def plot_frame(
    images: dict[int, np.ndarray],
    perceptions: dict[int, dict[str, Perception]],
    ground_truth: dict[int, tuple[np.ndarray, np.ndarray]],
    grid: BevGrid,
    out_path: Path,
    title: str,
    min_score: float,
) -> Path:
    """One PNG: a row per UAV (camera ``[H, W, 3]`` uint8 | ego-only BEV | collaborative BEV)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    uavs = sorted(perceptions)
    figure, axes = plt.subplots(len(uavs), 3, figsize=(11, 3.2 * len(uavs)), squeeze=False)
    for row, uav in enumerate(uavs):
        camera, solo, collab = axes[row]
        camera.imshow(images[uav])
        camera.set_axis_off()
        camera.set_title(f"UAV{uav} camera", fontsize=8)
        gt_boxes = ground_truth[uav][0]
        _draw_bev(solo, grid, perceptions[uav]["no_collab"], gt_boxes, min_score)
        solo.set_title(f"UAV{uav} no collaboration", fontsize=8)
        _draw_bev(collab, grid, perceptions[uav]["rsdfm"], gt_boxes, min_score)
        peers = ", ".join(str(p) for p in perceptions[uav]["rsdfm"].peers) or "none"
        collab.set_title(f"UAV{uav} RS-DFM (peers {peers})", fontsize=8)
    figure.suptitle(f"{title} — green: ground truth, red: detections (score ≥ {min_score})", fontsize=9)
    figure.tight_layout()
    out_path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(out_path, dpi=110)
    plt.close(figure)
    return out_path
