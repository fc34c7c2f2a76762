"""BEV training targets in a UAV's ground frame (Fiery / PowerBEV style).

All maps are ``[..., Y, X]`` on a :class:`~rsdfm.geometry.BevGrid` (row ↔ y, column ↔ x, cell centres at
``min + (i + ½)·res``). Boxes are rows ``x, y, z, w, l, h, yaw, vx, vy`` already in the ground frame.

- ``instance`` [T, Y, X] int64: 0 background, otherwise the sample's instance id (the same id for the same
  track at every time step, and in every UAV's maps), boxes filled as rotated rectangles (a box smaller
  than a cell still marks the cell holding its centre).
- ``semantic`` [Y, X] int64: 0 background, 1 + index in the configured segmentation classes (present frame).
- ``centerness`` [1, Y, X] float32: max over instances of exp(−d² / 2σ²), d in cells from the box centre.
- ``offset`` [2, Y, X] float32: (dx, dy) in cells from each instance cell to its box centre; 0 elsewhere.
- ``flow`` [T, 2, Y, X] float32: backward flow, (dx, dy) in cells from an instance's centre at t to its
  centre at t − 1, on that instance's cells at t; 0 at t = 0, where the instance is new, and off instances.
"""

from __future__ import annotations

import math

import numpy as np

from rsdfm.geometry import BevGrid, world_to_ground_points, wrap_angle


def boxes_in_ground_frame(boxes_world: np.ndarray, ground_pose) -> np.ndarray:
    """World boxes ``[M, 9]`` expressed in a UAV ground frame ``(x, y, yaw)``: positions, headings and
    velocities rotated into it; z and sizes unchanged. Works for numpy arrays and torch tensors."""
    yaw = float(ground_pose[2])
    out = boxes_world * 1  # a copy of the same type
    out[..., 0:2] = world_to_ground_points(boxes_world[..., 0:2], ground_pose)
    out[..., 6] = wrap_angle(boxes_world[..., 6] - yaw)
    # Velocities are directions: the rotation alone (the same map with the frame's origin at 0).
    out[..., 7:9] = world_to_ground_points(boxes_world[..., 7:9], (0.0, 0.0, yaw))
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


def bev_targets(
    grid: BevGrid,
    frames: list[tuple[np.ndarray, np.ndarray]],
    present: int,
    sigma: float,
    semantic_of_id: np.ndarray,
) -> dict[str, np.ndarray]:
    """Targets of one UAV.

    Args:
        grid: the BEV grid of the UAV's ground frame.
        frames: per time step ``(ids [K_t] int ≥ 1, boxes [K_t, 9] in the ground frame)``; only boxes of
            the segmentation classes.
        present: index of the present frame in ``frames``.
        sigma: centerness std in cells.
        semantic_of_id: ``[max_id + 1]`` semantic class (1-based) of every instance id.
    """
    height, width = grid.shape
    n_t = len(frames)
    instance = np.zeros((n_t, height, width), np.int64)
    centre_cells: list[dict[int, np.ndarray]] = []
    for t, (ids, boxes) in enumerate(frames):
        instance[t] = rasterise_boxes(grid, boxes, ids)
        col, row = grid.to_cell(boxes[:, 0], boxes[:, 1]) if len(boxes) else (np.zeros(0), np.zeros(0))
        centre_cells.append({int(i): np.array([c, r]) for i, c, r in zip(ids, col, row, strict=True)})
    max_id = len(semantic_of_id)
    # Per-id centre lookups at each time (NaN where absent), for offsets and flow.
    centres = np.full((n_t, max_id, 2), np.nan, np.float32)
    for t, cells in enumerate(centre_cells):
        for i, cell in cells.items():
            centres[t, i] = cell
    rows_idx, cols_idx = np.mgrid[0:height, 0:width].astype(np.float32)
    present_map = instance[present]
    semantic = semantic_of_id[present_map]
    on = present_map > 0
    offset = np.zeros((2, height, width), np.float32)
    offset[0][on] = centres[present, present_map[on], 0] - cols_idx[on]
    offset[1][on] = centres[present, present_map[on], 1] - rows_idx[on]
    ids_now = frames[present][0]
    centerness = centerness_map(grid, centres[present, ids_now] if len(ids_now) else np.zeros((0, 2)), sigma)
    flow = np.zeros((n_t, 2, height, width), np.float32)
    for t in range(1, n_t):
        motion = centres[t - 1] - centres[t]  # [max_id, 2], NaN where the instance is missing at t or t − 1
        motion = np.nan_to_num(motion, nan=0.0)
        on_t = instance[t] > 0
        flow[t, 0][on_t] = motion[instance[t][on_t], 0]
        flow[t, 1][on_t] = motion[instance[t][on_t], 1]
    return {
        "semantic": semantic.astype(np.int64),
        "instance": instance,
        "centerness": centerness[None],
        "offset": offset,
        "flow": flow,
    }
