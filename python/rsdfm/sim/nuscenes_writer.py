"""Writes simulated scenes in the nuScenes table layout, with every UAV as one camera of a shared sample.

Layout under the output directory::

    v1.0-trainval/{scene,sample,sample_data,calibrated_sensor,ego_pose,sensor,sample_annotation,instance,
                   category,attribute,visibility,log,map}.json
    samples/UAV_<k>/<scene>__UAV_<k>__<timestamp_us>.jpg
    depth/UAV_<k>/<same stem>.png     (optional: uint16 camera depth in centimetres, 65535 = no ground hit)
    maps/<log token>.png              (the scene's ground raster at 0.5 m per pixel, +y up)
    splits.json                       ({"train": [scene names], "val": [scene names]})

Conventions: the ego pose of a UAV camera is the drone body (hover point, yaw only); its calibrated
sensor is the camera on the body's gimbal (OpenCV axes, pitched down) with the intrinsics of the stored
image. Boxes are in the world: translation = box centre, size = (w, l, h), rotation = yaw quaternion
(w, x, y, z). Besides nuScenes' fields every annotation carries ``velocity`` (vx, vy in m/s, the
simulator's exact value), ``view_visibility`` (entry k for camera k, i.e. channel ``UAV_<k+1>``: the
visible fraction of the object's pixels in that image, or null when it does not project into it),
``num_views_visible`` (UAVs that see it) and ``num_lidar_pts`` = the number of visible pixels over all
views (so tools that drop boxes without points drop the unseen ones). ``visibility_token`` is the
nuScenes bin of the *largest* per-view fraction, i.e. how well the best-placed UAV sees the object.
"""

from __future__ import annotations

import hashlib
import itertools
import json
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image

from rsdfm.data.tables import TABLES

VERSION = "v1.0-trainval"

CATEGORIES = {
    "vehicle.car": "Passenger car, SUV.",
    "vehicle.truck": "Van or truck for goods.",
    "vehicle.bus.rigid": "Rigid bus.",
    "vehicle.bicycle": "Bicycle with its rider.",
    "human.pedestrian.adult": "Adult pedestrian.",
    "human.pedestrian.child": "Child pedestrian.",
}
ATTRIBUTES = {
    "vehicle.moving": "Vehicle is moving.",
    "vehicle.stopped": "Vehicle is stationary (waiting at a light or in a queue).",
    "cycle.with_rider": "There is a rider on the bicycle.",
    "pedestrian.moving": "The pedestrian is walking.",
    "pedestrian.standing": "The pedestrian is standing or waiting.",
}
VISIBILITY_LEVELS = (("1", "v0-40", 0.0), ("2", "v40-60", 0.4), ("3", "v60-80", 0.6), ("4", "v80-100", 0.8))


def token(*parts: Any) -> str:
    """A stable 32-hex-digit token derived from its parts (nuScenes tokens have this form)."""
    return hashlib.md5("/".join(map(str, parts)).encode()).hexdigest()


def visibility_token(fraction: float) -> str:
    """nuScenes visibility bin of a visible fraction."""
    for tok, _, lower in reversed(VISIBILITY_LEVELS):
        if fraction >= lower:
            return tok
    return VISIBILITY_LEVELS[0][0]


def camera_channel(index: int) -> str:
    """Sensor channel of UAV ``index`` (0-based): UAV_1, UAV_2, ..."""
    return f"UAV_{index + 1}"


class NuScenesWriter:
    """Accumulates table rows scene by scene; ``close()`` writes the JSON tables and the split file."""

    def __init__(self, root: Path, n_cameras: int, namespace: str) -> None:
        self.root = root
        self.namespace = namespace
        self.tables: dict[str, list[dict]] = {name: [] for name in TABLES}
        self.splits: dict[str, list[str]] = {"train": [], "val": []}
        (root / VERSION).mkdir(parents=True, exist_ok=True)
        (root / "maps").mkdir(exist_ok=True)
        for k in range(n_cameras):
            (root / "samples" / camera_channel(k)).mkdir(parents=True, exist_ok=True)
            self.tables["sensor"].append(
                {"token": token(namespace, "sensor", k), "channel": camera_channel(k), "modality": "camera"}
            )
        for name, description in CATEGORIES.items():
            self.tables["category"].append(
                {"token": token("category", name), "name": name, "description": description}
            )
        for name, description in ATTRIBUTES.items():
            self.tables["attribute"].append(
                {"token": token("attribute", name), "name": name, "description": description}
            )
        for tok, level, lower in VISIBILITY_LEVELS:
            upper = {"1": 40, "2": 60, "3": 80, "4": 100}[tok]
            self.tables["visibility"].append(
                {
                    "token": tok,
                    "level": level,
                    "description": f"visibility of whole object is between {round(lower * 100)} and {upper}%",
                }
            )

    # --- per scene ------------------------------------------------------------------------------------

    def begin_scene(
        self, name: str, description: str, location: str, ground_preview: np.ndarray, split: str
    ) -> None:
        self.scene_name = name
        self.log_token = token(self.namespace, "log", name)
        self.tables["log"].append(
            {
                "token": self.log_token,
                "logfile": name,
                "vehicle": "uav-swarm",
                "date_captured": "2026-01-01",
                "location": location,
            }
        )
        map_file = f"maps/{self.log_token}.png"
        Image.fromarray(ground_preview[::-1]).save(self.root / map_file)
        self.tables["map"].append(
            {
                "token": token(self.namespace, "map", name),
                "log_tokens": [self.log_token],
                "category": "semantic_prior",
                "filename": map_file,
            }
        )
        self.samples: list[dict] = []
        self.prev_sample_data: dict[int, dict] = {}
        self.annotations: dict[int, list[dict]] = {}  # agent id → its annotations in order
        self.agent_category: dict[int, str] = {}
        self.calibrated: dict[int, str] = {}
        self.splits[split].append(name)
        self.scene_description = description

    def add_calibration(self, camera: int, camera_to_body: np.ndarray, intrinsics: np.ndarray) -> None:
        from rsdfm.geometry import matrix_to_quaternion

        tok = token(self.namespace, "calibrated_sensor", self.scene_name, camera)
        self.calibrated[camera] = tok
        self.tables["calibrated_sensor"].append(
            {
                "token": tok,
                "sensor_token": token(self.namespace, "sensor", camera),
                "translation": camera_to_body[:3, 3].tolist(),
                "rotation": matrix_to_quaternion(camera_to_body[:3, :3]).tolist(),
                "camera_intrinsic": intrinsics.tolist(),
            }
        )

    def add_sample(self, frame: int, timestamp_us: int) -> str:
        tok = token(self.namespace, "sample", self.scene_name, frame)
        if self.samples:
            self.samples[-1]["next"] = tok
        self.samples.append(
            {
                "token": tok,
                "timestamp": timestamp_us,
                "prev": self.samples[-1]["token"] if self.samples else "",
                "next": "",
                "scene_token": token(self.namespace, "scene", self.scene_name),
            }
        )
        return tok

    def add_view(
        self,
        sample_token: str,
        frame: int,
        camera: int,
        timestamp_us: int,
        body_to_world: np.ndarray,
        image: np.ndarray,
        depth: np.ndarray | None,
        jpeg_quality: int,
    ) -> None:
        from rsdfm.geometry import matrix_to_quaternion

        channel = camera_channel(camera)
        stem = f"{self.scene_name}__{channel}__{timestamp_us}"
        filename = f"samples/{channel}/{stem}.jpg"
        Image.fromarray(image).save(self.root / filename, quality=jpeg_quality)
        if depth is not None:
            depth_dir = self.root / "depth" / channel
            depth_dir.mkdir(parents=True, exist_ok=True)
            centimetres = np.clip(np.round(depth * 100), 0, 65535).astype(np.uint16)
            Image.fromarray(centimetres).save(depth_dir / f"{stem}.png")
        ego_token = token(self.namespace, "ego_pose", self.scene_name, frame, camera)
        self.tables["ego_pose"].append(
            {
                "token": ego_token,
                "timestamp": timestamp_us,
                "translation": body_to_world[:3, 3].tolist(),
                "rotation": matrix_to_quaternion(body_to_world[:3, :3]).tolist(),
            }
        )
        row = {
            "token": token(self.namespace, "sample_data", self.scene_name, frame, camera),
            "sample_token": sample_token,
            "ego_pose_token": ego_token,
            "calibrated_sensor_token": self.calibrated[camera],
            "timestamp": timestamp_us,
            "fileformat": "jpg",
            "is_key_frame": True,
            "height": int(image.shape[0]),
            "width": int(image.shape[1]),
            "filename": filename,
            "prev": "",
            "next": "",
        }
        previous = self.prev_sample_data.get(camera)
        if previous is not None:
            previous["next"], row["prev"] = row["token"], previous["token"]
        self.prev_sample_data[camera] = row
        self.tables["sample_data"].append(row)

    def add_annotation(
        self,
        sample_token: str,
        agent_id: int,
        category: str,
        attribute: str,
        box: np.ndarray,
        view_visibility: list[float | None],
        num_views_visible: int,
        visible_pixels: int,
    ) -> None:
        """``box``: x, y, z (centre), w, l, h, yaw, vx, vy in the world."""
        from rsdfm.geometry import yaw_to_quaternion

        seen = [f for f in view_visibility if f is not None]
        tok = token(self.namespace, "sample_annotation", sample_token, agent_id)
        self.agent_category[agent_id] = category
        self.annotations.setdefault(agent_id, []).append(
            {
                "token": tok,
                "sample_token": sample_token,
                "instance_token": token(self.namespace, "instance", self.scene_name, agent_id),
                "visibility_token": visibility_token(max(seen) if seen else 0.0),
                "attribute_tokens": [token("attribute", attribute)],
                "translation": box[0:3].tolist(),
                "size": box[3:6].tolist(),
                "rotation": yaw_to_quaternion(float(box[6])).tolist(),
                "velocity": box[7:9].tolist(),
                "prev": "",
                "next": "",
                "num_lidar_pts": int(visible_pixels),
                "num_radar_pts": 0,
                "num_views_visible": int(num_views_visible),
                "view_visibility": [None if f is None else round(float(f), 4) for f in view_visibility],
            }
        )

    def end_scene(self) -> None:
        scene_token = token(self.namespace, "scene", self.scene_name)
        self.tables["sample"].extend(self.samples)
        self.tables["scene"].append(
            {
                "token": scene_token,
                "log_token": self.log_token,
                "nbr_samples": len(self.samples),
                "first_sample_token": self.samples[0]["token"],
                "last_sample_token": self.samples[-1]["token"],
                "name": self.scene_name,
                "description": self.scene_description,
            }
        )
        for agent_id, rows in self.annotations.items():
            # A track is continuous by construction (an agent exists from spawn until it leaves).
            for a, b in itertools.pairwise(rows):
                a["next"], b["prev"] = b["token"], a["token"]
            self.tables["sample_annotation"].extend(rows)
            self.tables["instance"].append(
                {
                    "token": rows[0]["instance_token"],
                    "category_token": token("category", self.agent_category[agent_id]),
                    "nbr_annotations": len(rows),
                    "first_annotation_token": rows[0]["token"],
                    "last_annotation_token": rows[-1]["token"],
                }
            )

    def close(self) -> None:
        for name, rows in self.tables.items():
            with open(self.root / VERSION / f"{name}.json", "w") as f:
                json.dump(rows, f, separators=(",", ":"))
        with open(self.root / "splits.json", "w") as f:
            json.dump(self.splits, f, indent=1)
