"""The UAV swarm: where each drone hovers, where its camera looks, and its pinhole intrinsics.

Each UAV looks at the shared area from its own direction: it hovers ``standoff`` metres from the area's
centre on bearing ``bearing``, heads back towards the centre turned by ``aim_offset`` (so the views cover
different parts of the area), and pitches its camera so the optical axis meets the ground
``look_distance`` ahead: pitch = atan(H / look_distance). The ground frame (docs/design.md §3) is then the
point under the camera with x along the heading, so the shared area lies ahead of the UAV and well
inside its [-75, 75]² BEV grid.

Air-Co-Pred's swarm (``rsdfm simulate --layout aircopred``) is a fixed rig instead: four drones 25 m from
the rig's origin on its ±x and ±y axes, all at 50 m, each heading to the origin with its camera pitched
55° down (:func:`rig_calibrations`); the rig itself stands still at one pose for every sample.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from rsdfm.geometry import camera_rotation, rigid_transform

HORIZONTAL_FOV_DEG = 70.0
DEFAULT_HEIGHTS = (30.0, 30.0, 30.0, 50.0, 70.0)

# Nominal placement per UAV slot (bearing from the centre in degrees, standoff m, aim offset deg,
# look distance m); slots beyond these repeat around the circle.
_SLOTS = (
    (180.0, 28.0, 12.0, 30.0),
    (-60.0, 28.0, -12.0, 30.0),
    (60.0, 28.0, 10.0, 30.0),
    (-135.0, 32.0, 0.0, 40.0),
    (20.0, 24.0, 0.0, 40.0),
)


def intrinsics_for(width: int, height: int, fov_deg: float = HORIZONTAL_FOV_DEG) -> np.ndarray:
    """K of a centred pinhole camera with square pixels and the given horizontal field of view."""
    f = (width / 2) / math.tan(math.radians(fov_deg) / 2)
    return np.array([[f, 0.0, width / 2], [0.0, f, height / 2], [0.0, 0.0, 1.0]])


@dataclass
class UavPlan:
    """One UAV's hover point, heading and camera pitch for a scene (world frame)."""

    x: float
    y: float
    altitude: float
    yaw: float
    pitch: float


def plan_swarm(rng: np.random.Generator, heights: tuple[float, ...]) -> list[UavPlan]:
    """Hover plans for a scene: nominal slots, jittered, with the whole formation rotated at random."""
    formation = rng.uniform(-math.pi, math.pi)
    plans = []
    for k, altitude in enumerate(heights):
        bearing, standoff, aim, look = _SLOTS[k % len(_SLOTS)]
        bearing = math.radians(bearing + 360.0 * (k // len(_SLOTS)) / 7 + rng.uniform(-12, 12)) + formation
        standoff += rng.uniform(-5, 5)
        aim = math.radians(aim + rng.uniform(-8, 8))
        look = look * (altitude / 30.0) ** 0.35 + rng.uniform(-4, 4)
        x, y = standoff * math.cos(bearing), standoff * math.sin(bearing)
        yaw = math.atan2(-y, -x) + aim
        pitch = math.atan2(altitude, look)
        plans.append(UavPlan(x, y, float(altitude), yaw, pitch))
    return plans


class HoverDrift:
    """Small frame-to-frame drift of a hovering UAV: a mean-reverting random walk in x, y, z and yaw."""

    def __init__(self, rng: np.random.Generator, n_uavs: int) -> None:
        self.rng = rng
        self.offset = np.zeros((n_uavs, 4))  # dx, dy, dz (m), dyaw (rad)
        self.scale = np.array([0.25, 0.25, 0.1, math.radians(0.4)])

    def step(self) -> np.ndarray:
        """Advance one keyframe and return the [N, 4] offsets."""
        self.offset = 0.8 * self.offset + self.rng.normal(0.0, 1.0, self.offset.shape) * self.scale
        return self.offset.copy()


def camera_pose(plan: UavPlan, drift: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(body_to_world, camera_to_body)`` 4×4: the body is the hover point with yaw only (the
    nuScenes ego pose); the camera sits at the body origin, pitched down on its gimbal."""
    yaw = plan.yaw + drift[3]
    c, s = math.cos(yaw), math.sin(yaw)
    body_rotation = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    body = rigid_transform(body_rotation, [plan.x + drift[0], plan.y + drift[1], plan.altitude + drift[2]])
    camera = rigid_transform(camera_rotation(0.0, plan.pitch), [0.0, 0.0, 0.0])
    return body, camera


# Air-Co-Pred's rig (as its tables have it): the rig's pose in the world (x, y, z metres; yaw in degrees,
# from its quaternion (w, z) ≈ (0.0448, 0.999)), the drones' placements in the rig frame and their pitch.
RIG_TRANSLATION = (-75.0, -25.0, 50.0)
RIG_YAW_DEG = 174.865
RIG_PLACEMENTS = ((25.0, 0.0), (0.0, -25.0), (-25.0, 0.0), (0.0, 25.0))
RIG_PITCH_DEG = 55.0


def rig_pose(altitude: float = RIG_TRANSLATION[2]) -> np.ndarray:
    """``[4, 4]`` rig → world of a rig at the world's origin at ``altitude`` with the rig's yaw (the
    writer's world offset moves it to :data:`RIG_TRANSLATION`)."""
    yaw = math.radians(RIG_YAW_DEG)
    c, s = math.cos(yaw), math.sin(yaw)
    return rigid_transform(np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]), [0.0, 0.0, altitude])


def rig_calibrations() -> list[np.ndarray]:
    """``[4, 4]`` camera → rig of each drone: at its placement (z 0: the rig's height), heading to the rig's
    origin, pitched :data:`RIG_PITCH_DEG` down."""
    pitch = math.radians(RIG_PITCH_DEG)
    return [
        rigid_transform(camera_rotation(math.atan2(-dy, -dx), pitch), [dx, dy, 0.0])
        for dx, dy in RIG_PLACEMENTS
    ]
