"""BEV training targets in a UAV's ground frame (Fiery / PowerBEV style).

All maps are ``[..., Y, X]`` on a :class:`~rsdfm.geometry.BevGrid` (row ↔ y, column ↔ x, cell centres at
``min + (i + ½)·res``). Boxes are rows ``x, y, z, w, l, h, yaw, vx, vy`` already in the ground frame.
:func:`instance_maps` rasterises a window of steps; :func:`segmentation_targets` derives the present
frame's semantic / centerness / offset maps from it and :func:`backward_flow` the flow over the window
(the fields of :class:`~rsdfm.data.sample.SegmentationTargets` and ``PredictionTargets``);
:func:`refine_tracks` repairs a window's tracks first, as DHD does.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from rsdfm.geometry import Array, BevGrid, world_to_ground_points, wrap_angle


def boxes_in_ground_frame(boxes_world: Array, ground_pose: Any) -> Array:
    """World boxes ``[M, 9]`` expressed in a UAV ground frame ``(x, y, yaw)``: positions, headings and
    velocities rotated into it; z and sizes unchanged. Works for numpy arrays and torch tensors."""
    yaw = float(ground_pose[2])
    out = boxes_world * 1  # a copy of the same type
    out[..., 0:2] = world_to_ground_points(boxes_world[..., 0:2], ground_pose)
    out[..., 6] = wrap_angle(boxes_world[..., 6] - yaw)
    # Velocities are directions: the rotation alone (the same map with the frame's origin at 0).
    out[..., 7:9] = world_to_ground_points(boxes_world[..., 7:9], (0.0, 0.0, yaw))
    return out


def refine_tracks(
    window: list[tuple[np.ndarray, np.ndarray, np.ndarray]], valid: np.ndarray, jitter: float = 1.0
) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """DHD's repair of the GT tracks of a window (``refine_instance_poly`` of its loader).

    Args:
        window: per step ``(tracks [K], boxes [K, 9], labels [K])``.
        valid: ``[T]`` bool, the steps that exist (the others stay as they are, empty).
        jitter: metres.

    Returns:
        The window with, from each track's first step on, a step it misses given its previous box (to the
        window's last valid step: a track that leaves stays where it was last seen), and a box that moved
        at most ``jitter`` in x and in y from its previous one (as refined) replaced by that one, so that
        noise in a standing object's annotation does not read as motion. Present tracks keep their order;
        filled ones follow in the order they first appeared.
    """
    previous: dict[int, tuple[np.ndarray, int]] = {}  # track → (its refined box, label) at the last step
    out = []
    for (tracks, boxes, labels), exists in zip(window, valid, strict=True):
        if not exists:
            out.append((tracks, boxes, labels))
            continue
        rows: dict[int, tuple[np.ndarray, int]] = {}
        for track, box, label in zip(tracks.tolist(), boxes, labels.tolist(), strict=True):
            before = previous.get(track)
            still = before is not None and bool(np.all(np.abs(box[:2] - before[0][:2]) <= jitter))
            rows[track] = (before[0] if still and before is not None else box, label)
        for track, row in previous.items():
            rows.setdefault(track, row)
        previous = rows
        out.append(
            (
                np.array(list(rows), np.int64),
                np.stack([box for box, _ in rows.values()]) if rows else np.zeros((0, 9)),
                np.array([label for _, label in rows.values()], np.int64),
            )
        )
    return out


def rasterise_boxes(grid: BevGrid, boxes: np.ndarray, values: np.ndarray) -> np.ndarray:
    """``[Y, X]`` int64 map with ``values[k]`` on the cells whose centres lie in box k (0 elsewhere)."""
    height, width = grid.shape
    out = np.zeros((height, width), np.int64)
    if len(boxes) == 0:
        return out
    res = grid.resolution
    cx, cy, yaw = boxes[:, 0], boxes[:, 1], boxes[:, 6]
    half_w, half_l = boxes[:, 3] / 2, boxes[:, 4] / 2
    radius = np.hypot(half_w, half_l)
    n = math.ceil(2 * radius.max() / res) + 2
    col0 = np.floor((cx - radius - grid.x_min) / res).astype(np.int64)
    row0 = np.floor((cy - radius - grid.y_min) / res).astype(np.int64)
    offsets = np.arange(n)
    cols = col0[:, None] + offsets[None, :]  # [K, n]
    rows = row0[:, None] + offsets[None, :]
    dx = (grid.x_min + (cols + 0.5) * res - cx[:, None])[:, None, :]  # [K, 1, n]
    dy = (grid.y_min + (rows + 0.5) * res - cy[:, None])[:, :, None]  # [K, n, 1]
    c, s = np.cos(yaw)[:, None, None], np.sin(yaw)[:, None, None]
    inside = (np.abs(c * dx + s * dy) <= half_l[:, None, None]) & (
        np.abs(-s * dx + c * dy) <= half_w[:, None, None]
    )
    # Boxes smaller than a cell: always mark the cell holding the centre.
    centre_col, centre_row = (
        np.floor((cx - grid.x_min) / res).astype(np.int64),
        np.floor((cy - grid.y_min) / res).astype(np.int64),
    )
    inside |= (rows[:, :, None] == centre_row[:, None, None]) & (
        cols[:, None, :] == centre_col[:, None, None]
    )
    rr = np.broadcast_to(rows[:, :, None], inside.shape)
    cc = np.broadcast_to(cols[:, None, :], inside.shape)
    inside &= (rr >= 0) & (rr < height) & (cc >= 0) & (cc < width)
    k, i, j = np.nonzero(inside)
    out[rr[k, i, j], cc[k, i, j]] = values[k]
    return out


def centerness_map(grid: BevGrid, centres_cell: np.ndarray, sigma: float) -> np.ndarray:
    """``[Y, X]`` float32: max over centres ``[K, 2]`` (col, row, continuous) of a Gaussian of std sigma."""
    height, width = grid.shape
    out = np.zeros(height * width, np.float32)
    if len(centres_cell) == 0:
        return out.reshape(height, width)
    r = math.ceil(3 * sigma)
    offsets = np.arange(-r, r + 1)
    cols = np.round(centres_cell[:, 0]).astype(np.int64)[:, None, None] + offsets[None, None, :]
    rows = np.round(centres_cell[:, 1]).astype(np.int64)[:, None, None] + offsets[None, :, None]
    cols, rows = np.broadcast_arrays(cols, rows)
    d2 = (cols - centres_cell[:, 0, None, None]) ** 2 + (rows - centres_cell[:, 1, None, None]) ** 2
    value = np.exp(-d2 / (2 * sigma**2)).astype(np.float32)
    ok = (cols >= 0) & (cols < width) & (rows >= 0) & (rows < height)
    np.maximum.at(out, rows[ok] * width + cols[ok], value[ok])
    return out.reshape(height, width)


def instance_maps(
    grid: BevGrid, frames: list[tuple[np.ndarray, np.ndarray]], num_ids: int
) -> tuple[np.ndarray, np.ndarray]:
    """Instance maps of one UAV over a window of steps.

    Args:
        grid: the BEV grid of the UAV's ground frame.
        frames: per step ``(ids [K_t] int in 1..num_ids − 1, boxes [K_t, 9] in the ground frame)``; only
            boxes of the segmentation classes.
        num_ids: one more than the largest id.

    Returns:
        ``instance [T, Y, X]`` int64 and ``centres [T, num_ids, 2]`` float32, the continuous (col, row)
        cell of each id's box centre at each step (NaN where the id is absent).
    """
    height, width = grid.shape
    instance = np.zeros((len(frames), height, width), np.int64)
    centres = np.full((len(frames), num_ids, 2), np.nan, np.float32)
    for t, (ids, boxes) in enumerate(frames):
        instance[t] = rasterise_boxes(grid, boxes, ids)
        if len(boxes):
            col, row = grid.to_cell(boxes[:, 0], boxes[:, 1])
            centres[t, ids] = np.stack([col, row], axis=1)
    return instance, centres


def segmentation_targets(
    grid: BevGrid,
    instance: np.ndarray,
    centres: np.ndarray,
    ids: np.ndarray,
    sigma: float,
    semantic_of_id: np.ndarray,
) -> dict[str, np.ndarray]:
    """``semantic``, ``centerness`` and ``offset`` of one frame from its ``instance [Y, X]`` map, the
    ``centres [num_ids, 2]`` of its ids, the ``ids [K]`` present, the centerness std in cells and the
    1-based semantic class of every id ``semantic_of_id [num_ids]``."""
    height, width = grid.shape
    rows_idx, cols_idx = np.mgrid[0:height, 0:width].astype(np.float32)
    on = instance > 0
    offset = np.zeros((2, height, width), np.float32)
    offset[0][on] = centres[instance[on], 0] - cols_idx[on]
    offset[1][on] = centres[instance[on], 1] - rows_idx[on]
    centerness = centerness_map(grid, centres[ids] if len(ids) else np.zeros((0, 2)), sigma)
    return {
        "semantic": semantic_of_id[instance].astype(np.int64),
        "centerness": centerness[None],
        "offset": offset,
    }


def backward_flow(instance: np.ndarray, centres: np.ndarray) -> np.ndarray:
    """``flow [T, 2, Y, X]`` float32 from ``instance [T, Y, X]`` and ``centres [T, num_ids, 2]``: on an
    instance's cells at t, (dx, dy) in cells from its centre at t to its centre at t − 1; NaN on the
    cells of an instance absent at t − 1 (new at t, as every instance at t = 0), whose motion is unknown
    (FIERY's ignore, not a zero motion); 0 off instances."""
    n_t, height, width = instance.shape
    flow = np.zeros((n_t, 2, height, width), np.float32)
    for t in range(n_t):
        # [num_ids, 2]; NaN where the instance is missing at t − 1 (or at t, where no cell reads it).
        motion = centres[t - 1] - centres[t] if t else np.full_like(centres[t], np.nan)
        on_t = instance[t] > 0
        flow[t, 0][on_t] = motion[instance[t][on_t], 0]
        flow[t, 1][on_t] = motion[instance[t][on_t], 1]
    return flow
