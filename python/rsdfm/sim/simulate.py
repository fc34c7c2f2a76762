"""One simulated scene, frame by frame: traffic, UAV hover drift, rendering and annotation.

Every scene draws its own random stream from ``(seed, scene index)``, so a scene is the same whatever
the number of scenes generated with it, and the whole dataset is deterministic for a seed and layout. The
layout (:class:`~rsdfm.sim.nuscenes_writer.Layout`) says how it is written and how the swarm flies: our
drones each on its own with hover drift, or Air-Co-Pred's fixed rig (:func:`rsdfm.sim.uavs.rig_calibrations`),
whose channels also record a sweep between keyframes.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from PIL import Image

from rsdfm.sim.nuscenes_writer import RSDFM_LAYOUT, Layout, NuScenesWriter
from rsdfm.sim.render import Lighting, RenderedView, Renderer
from rsdfm.sim.town import SHADOW_LEVEL, BoxMeshes, Town, build_town, draw_shadows
from rsdfm.sim.traffic import KEYFRAME_DT, SIM_DT, Agent, Traffic, agent_meshes
from rsdfm.sim.uavs import (
    DEFAULT_HEIGHTS,
    RIG_PLACEMENTS,
    HoverDrift,
    camera_pose,
    intrinsics_for,
    plan_swarm,
    rig_calibrations,
    rig_pose,
)

# A UAV "sees" an object when at least this many of its pixels and this fraction of them are visible.
MIN_VISIBLE_PIXELS = 2
MIN_VISIBLE_FRACTION = 0.1
FIRST_TIMESTAMP_S = 1_767_225_600  # 2026-01-01T00:00:00Z


@dataclass
class SimConfig:
    """What `rsdfm simulate` generates (``heights``: one per UAV; a shared-rig layout flies its rig's
    drones instead, all at the rig's height)."""

    scenes: int = 2
    frames: int = 10
    seed: int = 0
    image_size: tuple[int, int] = (1600, 900)  # (W, H)
    heights: tuple[float, ...] = field(default=DEFAULT_HEIGHTS)
    val_fraction: float = 0.15
    write_depth: bool = False
    jpeg_quality: int = 92
    layout: Layout = RSDFM_LAYOUT

    @property
    def uavs(self) -> int:
        """How many UAVs fly: the rig's with a shared-rig layout, else one per height."""
        return len(RIG_PLACEMENTS) if self.layout.shared_rig else len(self.heights)


@dataclass
class Snapshot:
    """The swarm's renders at one instant: agent states, poses and one render per UAV."""

    agents: list[Agent]
    bodies: list[np.ndarray]  # [4, 4] body → world per UAV (a shared rig: the rig, for every UAV)
    cameras: list[np.ndarray]  # [4, 4] camera → world per UAV
    views: list[RenderedView]


@dataclass
class Frame(Snapshot):
    """One keyframe of one scene (``timestamp`` in the layout's ticks) and, with a layout that has
    sweeps, the sweep recorded since the previous keyframe (None for the first)."""

    index: int = 0
    timestamp: int = 0
    sweep: Snapshot | None = None


class Scene:
    """A town, its lighting, its traffic and its swarm; ``frames()`` yields rendered keyframes."""

    def __init__(self, config: SimConfig, index: int) -> None:
        self.config, self.index = config, index
        self.rng = np.random.default_rng([config.seed, index])
        layout = config.layout
        if layout.shared_rig:
            self.rig_to_world: np.ndarray | None = rig_pose()
            self.camera_to_body = rig_calibrations()
            ground_xy = np.array([(self.rig_to_world @ c)[:2, 3] for c in self.camera_to_body])
        else:
            self.rig_to_world = None
            self.plans = plan_swarm(self.rng, tuple(config.heights))
            ground_xy = np.array([[p.x, p.y] for p in self.plans])
        self.town: Town = build_town(self.rng, ground_xy)
        self.lighting = Lighting.random(self.rng, self.town.sun_direction)
        self.renderer = Renderer(self.town.ground, self.lighting)
        self.traffic = Traffic(self.town, self.rng)
        if not layout.shared_rig:
            self.drift = HoverDrift(self.rng, len(self.plans))
            self.camera_to_body = [camera_pose(p, np.zeros(4))[1] for p in self.plans]
        width, height = config.image_size
        self.intrinsics = intrinsics_for(width, height)
        self.name = layout.scene_name.format(index + 1)

    @property
    def description(self) -> str:
        t = self.town
        return (
            f"{t.layout} layout, {t.lanes_ew}+{t.lanes_ns} lanes per direction, {self.lighting.kind}, "
            f"{len(t.static_meshes)} static boxes"
        )

    def _shadow_mask(self, meshes: BoxMeshes) -> np.ndarray:
        mask = Image.fromarray(self.town.static_shadow)
        draw_shadows(mask, meshes, self.town.sun_direction, SHADOW_LEVEL)
        return np.asarray(mask)

    def _snapshot(self) -> Snapshot:
        """Render every UAV's view of the traffic as it is now (our drones drift a step first)."""
        width, height = self.config.image_size
        agents = [copy.copy(a) for a in self.traffic.agents]
        dynamic = agent_meshes(agents)
        meshes = BoxMeshes.concatenate([self.town.static_meshes, dynamic])
        shadow = self._shadow_mask(dynamic)
        if self.rig_to_world is not None:
            bodies = [self.rig_to_world] * len(self.camera_to_body)
        else:
            bodies = [
                camera_pose(plan, offset)[0]
                for plan, offset in zip(self.plans, self.drift.step(), strict=True)
            ]
        cameras = [body @ cam_to_body for body, cam_to_body in zip(bodies, self.camera_to_body, strict=True)]
        views = [
            self.renderer.render(self.intrinsics, cam_to_world, width, height, meshes, shadow, self.rng)
            for cam_to_world in cameras
        ]
        return Snapshot(agents, bodies, cameras, views)

    def frames(self) -> Iterator[Frame]:
        traffic = self.traffic
        while traffic.t < -1e-9:  # warm-up: the junction fills before the first keyframe
            traffic.step()
        steps_per_keyframe = round(KEYFRAME_DT / SIM_DT)
        sweep_steps = self.config.layout.sweep_steps
        ticks = self.config.layout.ticks_per_second
        for f in range(self.config.frames):
            sweep = None
            if f:
                for step in range(steps_per_keyframe):
                    if step == sweep_steps:
                        sweep = self._snapshot()
                    traffic.step()
            now = self._snapshot()
            timestamp = (FIRST_TIMESTAMP_S + self.index * 3600) * ticks + round(f * KEYFRAME_DT * ticks)
            yield Frame(now.agents, now.bodies, now.cameras, now.views, f, timestamp, sweep)


def agent_box(agent: Agent) -> np.ndarray:
    """World box ``x, y, z (centre), w, l, h, yaw, vx, vy`` of an agent."""
    return np.array(
        [
            agent.x,
            agent.y,
            agent.height / 2,
            agent.width,
            agent.length,
            agent.height,
            agent.yaw,
            agent.vx,
            agent.vy,
        ]
    )


def agent_attribute(agent: Agent) -> str:
    moving = math.hypot(agent.vx, agent.vy) > 0.2
    if agent.label == "vehicle":
        return "vehicle.moving" if moving else "vehicle.stopped"
    if agent.label == "bicycle":
        return "cycle.with_rider"
    return "pedestrian.moving" if moving else "pedestrian.standing"


def view_visibility(views: list[RenderedView], agent_id: int) -> tuple[list[float | None], int, int]:
    """Per view visible fraction (None outside the image), number of views that see it, visible pixels."""
    fractions: list[float | None] = []
    seeing, pixels = 0, 0
    for view in views:
        total = view.unoccluded.get(agent_id, 0)
        shown = view.visible.get(agent_id, 0)
        if total == 0:
            fractions.append(None)
            continue
        fraction = shown / total
        fractions.append(fraction)
        pixels += shown
        seeing += shown >= MIN_VISIBLE_PIXELS and fraction >= MIN_VISIBLE_FRACTION
    return fractions, seeing, pixels


def write_scene(
    scene: Scene, writer: NuScenesWriter, split: str, on_frame: Callable[[], object] | None = None
) -> None:
    """Simulate and render one scene into the writer."""
    layout = scene.config.layout
    ground = scene.town.ground
    preview = ground[:: layout.map_stride, :: layout.map_stride]
    writer.begin_scene(scene.name, scene.description, scene.town.layout, preview, split)
    for k, cam_to_body in enumerate(scene.camera_to_body):
        writer.add_calibration(k, cam_to_body, scene.intrinsics)
    camera_stamp = None
    # A sweep is recorded sweep_steps simulation steps after the previous keyframe's images.
    sweep_delay = round((layout.sweep_steps or 0) * SIM_DT * layout.ticks_per_second)
    for frame in scene.frames():
        sample = writer.add_sample(frame.index, frame.timestamp)
        rig = (
            writer.add_ego_pose((frame.index,), frame.timestamp, frame.bodies[0])
            if layout.shared_rig
            else None
        )
        if frame.sweep is not None and camera_stamp is not None:
            stamp = camera_stamp + sweep_delay
            _write_snapshot(scene, writer, frame.sweep, sample, frame.index, stamp, rig, key_frame=False)
        camera_stamp = frame.timestamp - layout.camera_delay
        _write_snapshot(scene, writer, frame, sample, frame.index, camera_stamp, rig, key_frame=True)
        if on_frame is not None:
            on_frame()
    writer.end_scene()


def _write_snapshot(
    scene: Scene,
    writer: NuScenesWriter,
    snapshot: Snapshot,
    sample: str,
    frame: int,
    camera_stamp: int,
    rig: str | None,
    key_frame: bool,
) -> None:
    """One instant's images (and, for a keyframe, annotations) into ``sample``: every camera's at
    ``camera_stamp``, the lidar's ``lidar_delay − camera_delay`` before; ``rig`` is the sample's ego pose
    (None: one per drone body)."""
    layout = scene.config.layout
    seen = []
    for agent in snapshot.agents:
        fractions, seeing, pixels = view_visibility(snapshot.views, agent.agent_id)
        seen.append(seeing > 0)
        if key_frame:
            writer.add_annotation(
                sample,
                agent.agent_id,
                agent.category,
                agent_attribute(agent),
                agent_box(agent),
                fractions,
                seeing,
                int(seeing > 0) if layout.lidar else pixels,
            )
    for k, view in enumerate(snapshot.views):
        depth = view.depth if scene.config.write_depth and key_frame else None
        ego = rig if rig is not None else writer.add_ego_pose((frame, k), camera_stamp, snapshot.bodies[k])
        writer.add_view(
            sample, frame, k, camera_stamp, ego, view.image, depth, scene.config.jpeg_quality, key_frame
        )
    if layout.lidar and rig is not None:
        # One point at the centre of every object a UAV sees, in the rig (= lidar) frame.
        centres = np.array([agent_box(a)[:3] for a, s in zip(snapshot.agents, seen, strict=True) if s])
        points = np.linalg.inv(snapshot.bodies[0]) @ np.c_[centres.reshape(-1, 3), np.ones(len(centres))].T
        stamp = camera_stamp - (layout.lidar_delay - layout.camera_delay)
        writer.add_lidar(sample, frame, stamp, rig, points[:3].T, key_frame)


def simulate_dataset(out: Path, config: SimConfig, progress: bool = True) -> dict:
    """Generate ``config.scenes`` scenes under ``out`` in ``config.layout``; returns a small summary."""
    from tqdm import tqdm

    # The last scenes form the val split; a positive fraction keeps at least one when there are two or more.
    n_val = round(config.scenes * config.val_fraction)
    if config.val_fraction > 0 and config.scenes >= 2:
        n_val = max(n_val, 1)
    layout = config.layout
    namespace = (
        f"rsdfm-sim-{config.seed}" if layout.name == "rsdfm" else f"rsdfm-sim-{layout.name}-{config.seed}"
    )
    writer = NuScenesWriter(out, config.uavs, namespace, layout)
    bar = tqdm(total=config.scenes * config.frames, unit="frame", desc="simulate", disable=not progress)
    for index in range(config.scenes):
        split = "val" if index >= config.scenes - n_val else "train"
        write_scene(Scene(config, index), writer, split, on_frame=bar.update)
    bar.close()
    writer.close()
    return {
        "layout": layout.name,
        "scenes": config.scenes,
        "frames": config.frames,
        "samples": len(writer.tables["sample"]),
        "annotations": len(writer.tables["sample_annotation"]),
        "instances": len(writer.tables["instance"]),
        "train_scenes": len(writer.splits["train"]),
        "val_scenes": len(writer.splits["val"]),
    }


def benchmark_frames(config: SimConfig, frames: int) -> dict:
    """Time the simulation of ``frames`` keyframes of one scene (traffic, shadows and every UAV's render;
    no file writing). Returns seconds per frame, wall clock and process CPU, and the scene build time."""
    import time

    start = time.perf_counter()
    scene = Scene(SimConfig(**{**config.__dict__, "frames": frames + 1}), 0)
    build = time.perf_counter() - start
    iterator = scene.frames()
    next(iterator)  # the first keyframe also pays for the warm-up traffic
    wall, cpu = [], []
    for _ in range(frames):
        w0, c0 = time.perf_counter(), time.process_time()
        next(iterator)
        wall.append(time.perf_counter() - w0)
        cpu.append(time.process_time() - c0)
    return {
        "image_size": list(config.image_size),
        "uavs": config.uavs,
        "frames_timed": frames,
        "scene_build_s": round(build, 3),
        "frame_wall_s": {"median": round(float(np.median(wall)), 4), "min": round(min(wall), 4)},
        "frame_cpu_s": {"median": round(float(np.median(cpu)), 4), "min": round(min(cpu), 4)},
    }
