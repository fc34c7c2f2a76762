"""Frames, grids and the ground-plane depth bound shared by the simulator, the loader and the model.

Conventions (docs/design.md §3–§4):
- World: right-handed, z up, metres; the ground is the plane z = 0.
- Camera: OpenCV (x right, y down, z forward); ``cam_to_world`` is a 4×4 rigid transform.
- Pixels: continuous image coordinates (u, v) have pixel *corners* at integers, so pixel (i, j) (row i,
  column j) covers [j, j + 1) × [i, i + 1) and is centred at (j + ½, i + ½); a W × H image spans
  [0, W) × [0, H) and a principal point at the image centre is cx = W/2, cy = H/2. The simulator renders
  with this convention; under it, resizing an image by s maps K to diag(s, s, 1)·K exactly. (OpenCV's
  convention puts pixel centres at integers, cx ≈ (W − 1)/2; K in that convention is off by ½(s − 1) px
  after the same resize.)
- UAV ground frame G_i: origin at the ground point under the camera, x = camera heading projected on the
  ground, z up. Its pose in the world is SE(2) ``(x, y, yaw)``.
- BEV tensors are ``[C, Y, X]``; row r ↔ y = y_min + (r + ½)·res, column c ↔ x = x_min + (c + ½)·res.

Functions accept numpy arrays or torch tensors (they use only operators both support), so the simulator's
numpy code and the model's autograd code share one implementation.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, TypeVar

import numpy as np

Array = TypeVar("Array", Any, np.ndarray)  # numpy array or torch tensor


@dataclass(frozen=True)
class BevGrid:
    """An axis-aligned BEV grid in a UAV ground frame (metres)."""

    x_min: float
    x_max: float
    y_min: float
    y_max: float
    resolution: float

    @classmethod
    def square(cls, half_extent: float, resolution: float) -> BevGrid:
        """The grid [-half_extent, half_extent]² (the paper's long range is ``square(75, 0.75)``)."""
        return cls(-half_extent, half_extent, -half_extent, half_extent, resolution)

    @property
    def width(self) -> int:
        """Number of columns X."""
        return round((self.x_max - self.x_min) / self.resolution)

    @property
    def height(self) -> int:
        """Number of rows Y."""
        return round((self.y_max - self.y_min) / self.resolution)

    @property
    def shape(self) -> tuple[int, int]:
        """``(Y, X)``."""
        return self.height, self.width

    def as_tuple(self) -> tuple[float, float, float, float, float]:
        """``(x_min, x_max, y_min, y_max, resolution)``, the form the wire format carries."""
        return (self.x_min, self.x_max, self.y_min, self.y_max, self.resolution)

    def cell_centres(self) -> tuple[np.ndarray, np.ndarray]:
        """Centre coordinates ``(xs [X], ys [Y])`` of the columns and rows."""
        xs = self.x_min + (np.arange(self.width) + 0.5) * self.resolution
        ys = self.y_min + (np.arange(self.height) + 0.5) * self.resolution
        return xs, ys

    def central_crop(self, half_extent: float) -> tuple[slice, slice]:
        """``(rows, cols)`` slices of the central [-half_extent, half_extent]² window (the short range)."""
        col0 = round((-half_extent - self.x_min) / self.resolution)
        row0 = round((-half_extent - self.y_min) / self.resolution)
        n = round(2 * half_extent / self.resolution)
        return slice(row0, row0 + n), slice(col0, col0 + n)

    def to_cell(self, x: Array, y: Array) -> tuple[Array, Array]:
        """Continuous ``(col, row)`` coordinates of metric points; cell centres sit at integers."""
        return (x - self.x_min) / self.resolution - 0.5, (y - self.y_min) / self.resolution - 0.5


# --- SE(2) ---------------------------------------------------------------------------------------


def se2_matrix(pose: Any) -> np.ndarray:
    """3×3 homogeneous matrix of an SE(2) pose ``(x, y, yaw)``."""
    x, y, yaw = (float(v) for v in pose)
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, x], [s, c, y], [0.0, 0.0, 1.0]])


def relative_se2(src_pose: Any, dst_pose: Any) -> np.ndarray:
    """T_src→dst = G_dst⁻¹ ∘ G_src: maps points of the sender's ground frame into the receiver's."""
    return np.linalg.inv(se2_matrix(dst_pose)) @ se2_matrix(src_pose)


def wrap_angle(angle: Array) -> Array:
    """Angles wrapped into [-π, π)."""
    return (angle + math.pi) % (2 * math.pi) - math.pi


# --- Camera poses and ground frames ------------------------------------------------------------------


def ground_pose_from_camera(cam_to_world: np.ndarray) -> tuple[np.ndarray, float]:
    """SE(2) pose ``(x, y, yaw)`` of the UAV ground frame and the altitude, from a camera pose.

    The heading is the camera's optical axis (OpenCV +z) projected on the ground; for a camera looking
    straight down the image "up" direction (−y) is used instead.
    """
    rotation, centre = cam_to_world[:3, :3], cam_to_world[:3, 3]
    forward = rotation[:, 2]
    if math.hypot(forward[0], forward[1]) < 1e-6:
        forward = -rotation[:, 1]
    yaw = math.atan2(forward[1], forward[0])
    return np.array([centre[0], centre[1], yaw]), float(centre[2])


def world_to_ground_points(points_xy: Array, ground_pose: Any) -> Array:
    """World ``[..., 2]`` points expressed in a UAV ground frame ``(x, y, yaw)``."""
    gx, gy, yaw = (float(v) for v in ground_pose)
    c, s = math.cos(yaw), math.sin(yaw)
    dx, dy = points_xy[..., 0] - gx, points_xy[..., 1] - gy
    out = points_xy * 0
    out[..., 0] = c * dx + s * dy
    out[..., 1] = -s * dx + c * dy
    return out


def box_corners_xy(
    centre_xy: np.ndarray, length: np.ndarray, width: np.ndarray, yaw: np.ndarray
) -> np.ndarray:
    """``[K, 4, 2]`` ground-plane corners of oriented boxes, counter-clockwise seen from +z, starting at
    front-left: (+l/2, +w/2), (−l/2, +w/2), (−l/2, −w/2), (+l/2, −w/2) in each box's own frame.

    Args:
        centre_xy: ``[K, 2]`` box centres; length: ``[K]`` along the heading ``yaw`` ``[K]``; width: ``[K]``
            across it. Corners are in the frame the centres and headings are given in.
    """
    centre_xy, length, width, yaw = (np.asarray(a, dtype=np.float64) for a in (centre_xy, length, width, yaw))
    signs = np.array([[1.0, 1.0], [-1.0, 1.0], [-1.0, -1.0], [1.0, -1.0]])
    along = signs[None, :, 0] * length[:, None] / 2  # [K, 4]
    across = signs[None, :, 1] * width[:, None] / 2
    c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
    return np.stack(
        [centre_xy[:, 0, None] + c * along - s * across, centre_xy[:, 1, None] + s * along + c * across],
        axis=-1,
    )


# --- Ground-plane depth bound (paper eq. 3) ------------------------------------------------------


def depth_upper_bound(
    pixels_uv: Array, intrinsics: Array, cam_to_world: Array, max_depth: float, ground_z: float = 0.0
) -> Array:
    """Depth (along the optical axis) at which each pixel's ray meets the ground plane.

    Args:
        pixels_uv: ``[..., P, 2]`` pixel coordinates in the stored image.
        intrinsics: ``[..., 3, 3]`` K.
        cam_to_world: ``[..., 4, 4]`` camera pose.
        max_depth: depth given to pixels at or above the horizon, and the cap for grazing rays.
        ground_z: height of the ground plane in the world.

    Returns:
        ``[..., P]`` D(u, v) in metres, in (0, max_depth]. The ray r = R K⁻¹ [u, v, 1]ᵀ has unit
        optical-axis component, so the ray parameter where it meets z = ground_z is the camera depth.
    """
    u, v = pixels_uv[..., 0], pixels_uv[..., 1]
    fx, fy = intrinsics[..., 0, 0, None], intrinsics[..., 1, 1, None]
    cx, cy = intrinsics[..., 0, 2, None], intrinsics[..., 1, 2, None]
    # z-component (world) of R K⁻¹ [u, v, 1]ᵀ.
    r_z = (
        cam_to_world[..., 2, 0, None] * (u - cx) / fx
        + cam_to_world[..., 2, 1, None] * (v - cy) / fy
        + cam_to_world[..., 2, 2, None]
    )
    height = cam_to_world[..., 2, 3, None] - ground_z
    below_horizon = r_z < -1e-9
    safe_rz = r_z * below_horizon + (-1.0) * ~below_horizon  # avoid dividing by ~0 above the horizon
    depth = height / -safe_rz
    depth = depth * below_horizon + max_depth * ~below_horizon
    return depth.clip(1e-3, max_depth)


# --- Rotations (nuScenes stores quaternions as w, x, y, z) ------------------------------------------


def quaternion_to_matrix(quaternion: Any) -> np.ndarray:
    """3×3 rotation matrix of a quaternion ``(w, x, y, z)`` (normalised first)."""
    w, x, y, z = np.asarray(quaternion, dtype=np.float64) / np.linalg.norm(quaternion)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def matrix_to_quaternion(rotation: np.ndarray) -> np.ndarray:
    """Quaternion ``(w, x, y, z)`` with w ≥ 0 of a 3×3 rotation matrix (Shepperd's method)."""
    m = np.asarray(rotation, dtype=np.float64)
    trace = m[0, 0] + m[1, 1] + m[2, 2]
    if trace > 0:
        s = 2.0 * math.sqrt(1.0 + trace)
        q = [0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = 2.0 * math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        q = [(m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s]
    elif m[1, 1] > m[2, 2]:
        s = 2.0 * math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        q = [(m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s]
    else:
        s = 2.0 * math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        q = [(m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s]
    quaternion = np.array(q)
    return quaternion if quaternion[0] >= 0 else -quaternion


def yaw_to_quaternion(yaw: float) -> np.ndarray:
    """Quaternion ``(w, x, y, z)`` of a rotation by ``yaw`` about the world z axis."""
    return np.array([math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)])


def quaternion_yaw(quaternion: Any) -> float:
    """Heading of a quaternion ``(w, x, y, z)``: its rotated x axis projected on the ground."""
    w, x, y, z = (float(v) for v in quaternion)
    return math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def rigid_transform(rotation: np.ndarray, translation: Any) -> np.ndarray:
    """4×4 homogeneous transform from a 3×3 rotation and a translation."""
    transform = np.eye(4)
    transform[:3, :3] = rotation
    transform[:3, 3] = np.asarray(translation, dtype=np.float64)
    return transform


def camera_rotation(yaw: float, pitch: float, roll: float = 0.0) -> np.ndarray:
    """OpenCV camera → world rotation of a camera whose optical axis has heading ``yaw`` and looks
    ``pitch`` radians below the horizon, rolled by ``roll`` about the optical axis.

    Columns are the camera axes in the world: x right, y down, z forward (all right-handed, z up world).
    """
    cy, sy, cp, sp = math.cos(yaw), math.sin(yaw), math.cos(pitch), math.sin(pitch)
    forward = np.array([cp * cy, cp * sy, -sp])
    right = np.array([sy, -cy, 0.0])
    down = np.cross(forward, right)
    if roll:
        cr, sr = math.cos(roll), math.sin(roll)
        right, down = cr * right + sr * down, -sr * right + cr * down
    return np.stack([right, down, forward], axis=1)
