"""One simulated scene, frame by frame: traffic, UAV hover drift, rendering and annotation.

Every scene draws its own random stream from ``(seed, scene index)``, so a scene is the same whatever
the number of scenes generated with it, and the whole dataset is deterministic for a seed.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from PIL import Image

from rsdfm.sim.nuscenes_writer import NuScenesWriter
from rsdfm.sim.render import Lighting, RenderedView, Renderer
from rsdfm.sim.town import SHADOW_LEVEL, BoxMeshes, Town, build_town, draw_shadows
from rsdfm.sim.traffic import KEYFRAME_DT, SIM_DT, Agent, Traffic, agent_meshes
from rsdfm.sim.uavs import DEFAULT_HEIGHTS, HoverDrift, UavPlan, camera_pose, intrinsics_for, plan_swarm

# A UAV "sees" an object when at least this many of its pixels and this fraction of them are visible.
MIN_VISIBLE_PIXELS = 2
MIN_VISIBLE_FRACTION = 0.1
FIRST_TIMESTAMP_US = 1_767_225_600_000_000  # 2026-01-01T00:00:00Z


@dataclass
class SimConfig:
    """What `rsdfm simulate` generates."""

    scenes: int = 2
    frames: int = 10
    seed: int = 0
    image_size: tuple[int, int] = (1600, 900)  # (W, H)
    heights: tuple[float, ...] = field(default=DEFAULT_HEIGHTS)
    val_fraction: float = 0.15
    write_depth: bool = False
    jpeg_quality: int = 92


@dataclass
class Frame:
    """One keyframe of one scene: agent states, camera poses and renders."""

    index: int
    timestamp_us: int
    agents: list[Agent]
    bodies: list[np.ndarray]  # [4, 4] body → world per UAV
    cameras: list[np.ndarray]  # [4, 4] camera → world per UAV
    views: list[RenderedView]


class Scene:
    """A town, its lighting, its traffic and its swarm; ``frames()`` yields rendered keyframes."""

    def __init__(self, config: SimConfig, index: int) -> None:
        self.config, self.index = config, index
        self.rng = np.random.default_rng([config.seed, index])
        self.plans: list[UavPlan] = plan_swarm(self.rng, tuple(config.heights))
        self.town: Town = build_town(self.rng, np.array([[p.x, p.y] for p in self.plans]))
        self.lighting = Lighting.random(self.rng, self.town.sun_direction)
        self.renderer = Renderer(self.town.ground, self.lighting)
        self.traffic = Traffic(self.town, self.rng)
        self.drift = HoverDrift(self.rng, len(self.plans))
        width, height = config.image_size
        self.intrinsics = intrinsics_for(width, height)
        self.camera_to_body = [camera_pose(p, np.zeros(4))[1] for p in self.plans]
        self.name = f"scene-{index + 1:04d}"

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

    def frames(self) -> Iterator[Frame]:
        width, height = self.config.image_size
        traffic = self.traffic
        while traffic.t < -1e-9:  # warm-up: the junction fills before the first keyframe
            traffic.step()
        steps_per_keyframe = round(KEYFRAME_DT / SIM_DT)
        for f in range(self.config.frames):
            if f:
                for _ in range(steps_per_keyframe):
                    traffic.step()
            snapshot = [copy.copy(a) for a in traffic.agents]
            dynamic = agent_meshes(snapshot)
            meshes = BoxMeshes.concatenate([self.town.static_meshes, dynamic])
            shadow = self._shadow_mask(dynamic)
            offsets = self.drift.step()
            bodies, cameras, views = [], [], []
            for plan, offset, cam_to_body in zip(self.plans, offsets, self.camera_to_body, strict=True):
                body, _ = camera_pose(plan, offset)
                cam_to_world = body @ cam_to_body
                views.append(
                    self.renderer.render(
                        self.intrinsics, cam_to_world, width, height, meshes, shadow, self.rng
                    )
                )
                bodies.append(body)
                cameras.append(cam_to_world)
            timestamp = FIRST_TIMESTAMP_US + self.index * 3_600_000_000 + round(f * KEYFRAME_DT * 1e6)
            yield Frame(f, timestamp, snapshot, bodies, cameras, views)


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
    ground = scene.town.ground
    preview = ground[::5, ::5]  # 0.5 m per pixel
    writer.begin_scene(scene.name, scene.description, scene.town.layout, preview, split)
    for k, cam_to_body in enumerate(scene.camera_to_body):
        writer.add_calibration(k, cam_to_body, scene.intrinsics)
    for frame in scene.frames():
        sample = writer.add_sample(frame.index, frame.timestamp_us)
        for k, view in enumerate(frame.views):
            depth = view.depth if scene.config.write_depth else None
            writer.add_view(
                sample,
                frame.index,
                k,
                frame.timestamp_us,
                frame.bodies[k],
                view.image,
                depth,
                scene.config.jpeg_quality,
            )
        for agent in frame.agents:
            fractions, seeing, pixels = view_visibility(frame.views, agent.agent_id)
            writer.add_annotation(
                sample,
                agent.agent_id,
                agent.category,
                agent_attribute(agent),
                agent_box(agent),
                fractions,
                seeing,
                pixels,
            )
        if on_frame is not None:
            on_frame()
    writer.end_scene()


def simulate_dataset(out: Path, config: SimConfig, progress: bool = True) -> dict:
    """Generate ``config.scenes`` scenes under ``out``; returns a small summary."""
    from tqdm import tqdm

    # The last scenes form the val split; a positive fraction keeps at least one when there are two or more.
    n_val = round(config.scenes * config.val_fraction)
    if config.val_fraction > 0 and config.scenes >= 2:
        n_val = max(n_val, 1)
    writer = NuScenesWriter(out, len(config.heights), namespace=f"rsdfm-sim-{config.seed}")
    bar = tqdm(total=config.scenes * config.frames, unit="frame", desc="simulate", disable=not progress)
    for index in range(config.scenes):
        split = "val" if index >= config.scenes - n_val else "train"
        write_scene(Scene(config, index), writer, split, on_frame=bar.update)
    bar.close()
    writer.close()
    return {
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
        "uavs": len(config.heights),
        "frames_timed": frames,
        "scene_build_s": round(build, 3),
        "frame_wall_s": {"median": round(float(np.median(wall)), 4), "min": round(min(wall), 4)},
        "frame_cpu_s": {"median": round(float(np.median(cpu)), 4), "min": round(min(cpu), 4)},
    }
