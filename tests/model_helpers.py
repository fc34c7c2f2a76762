"""Synthetic camera rigs for the model tests: UAVs around a shared area, each looking at a ground point,
and a frame of random images from such a rig."""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np
import torch

from rsdfm.geometry import ground_pose_from_camera

if TYPE_CHECKING:
    from rsdfm.config import RunConfig


def look_at(camera: np.ndarray, target: np.ndarray) -> np.ndarray:
    """4×4 OpenCV camera→world pose of a camera at ``camera`` looking at ``target`` (world, z up)."""
    forward = (target - camera) / np.linalg.norm(target - camera)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    pose = np.eye(4)
    pose[:3, :3] = np.stack([right, down, forward], axis=1)
    pose[:3, 3] = camera
    return pose


def intrinsics_for(width: int, height: int, hfov_deg: float = 70.0) -> np.ndarray:
    """K of a centred pinhole camera in the project's pixel-corner convention (:mod:`rsdfm.geometry`):
    pixel (i, j) is centred at (j + ½, i + ½), so the image centre is (W/2, H/2)."""
    focal = (width / 2) / math.tan(math.radians(hfov_deg) / 2)
    return np.array([[focal, 0.0, width / 2], [0.0, focal, height / 2], [0.0, 0.0, 1.0]])


def uav_rig(
    width: int, height: int, altitudes: tuple[float, ...] = (30.0, 30.0, 30.0, 50.0, 70.0), seed: int = 0
) -> dict[str, torch.Tensor]:
    """N UAVs on a ring around the origin, each looking at a ground point near the centre.

    Returns float32 ``intrinsics [N, 3, 3]``, ``cam_to_world [N, 4, 4]``, ``ground_pose [N, 3]``,
    ``altitude [N]``, and float64 ``look_at [N, 3]``, the world ground point on each optical axis.
    """
    rng = np.random.default_rng(seed)
    poses, grounds, heights, targets = [], [], [], []
    for k, altitude in enumerate(altitudes):
        angle = 2 * math.pi * k / len(altitudes) + rng.uniform(-0.2, 0.2)
        camera = np.array([40 * math.cos(angle), 40 * math.sin(angle), altitude])
        target = np.array([rng.uniform(-10, 10), rng.uniform(-10, 10), 0.0])
        pose = look_at(camera, target)
        ground, h = ground_pose_from_camera(pose)
        poses.append(pose)
        grounds.append(ground)
        heights.append(h)
        targets.append(target)
    count = len(altitudes)
    return {
        "intrinsics": torch.tensor(np.stack([intrinsics_for(width, height)] * count), dtype=torch.float32),
        "cam_to_world": torch.tensor(np.stack(poses), dtype=torch.float32),
        "ground_pose": torch.tensor(np.stack(grounds), dtype=torch.float32),
        "altitude": torch.tensor(heights, dtype=torch.float32),
        "look_at": torch.tensor(np.stack(targets), dtype=torch.float64),
    }


def frame(config: RunConfig, altitudes: tuple[float, ...] = (30.0, 50.0, 70.0), seed: int = 0) -> tuple:
    """One frame of N UAVs: ``(images [1, N, 3, H, W], intrinsics, cam_to_world, ground_pose)`` and
    ``altitude [1, N]``."""
    enc = config.model.encoder
    rig = uav_rig(enc.image_width, enc.image_height, altitudes=altitudes, seed=seed)
    images = torch.rand(
        1, len(altitudes), 3, enc.image_height, enc.image_width, generator=torch.Generator().manual_seed(seed)
    )
    inputs = (images, *(rig[k][None] for k in ("intrinsics", "cam_to_world", "ground_pose")))
    return inputs, rig["altitude"][None]
