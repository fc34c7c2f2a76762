"""Writes simulated scenes in the nuScenes table layout, with every UAV as one camera of a shared sample.

Two layouts (:class:`Layout`), chosen with ``rsdfm simulate --layout``:

``rsdfm`` (ours), under the output directory::

    v1.0-trainval/{scene,sample,sample_data,calibrated_sensor,ego_pose,sensor,sample_annotation,instance,
                   category,attribute,visibility,log,map}.json
    samples/UAV_<k>/<scene>__UAV_<k>__<timestamp_us>.jpg
    depth/UAV_<k>/<same stem>.png     (optional: uint16 camera depth in centimetres, 65535 = no ground hit)
    maps/<log token>.png              (the scene's ground raster at 0.5 m per pixel, +y up)
    splits.json                       ({"train": [scene names], "val": [scene names]})

The ego pose of a UAV camera is the drone body (hover point, yaw only); its calibrated sensor is the
camera on the body's gimbal (OpenCV axes, pitched down) with the intrinsics of the stored image.
Timestamps are microseconds, keyframes at 2 Hz. Besides nuScenes' fields every annotation carries
``velocity`` (vx, vy in m/s, the simulator's exact value), ``view_visibility`` (entry k for camera k, i.e.
channel ``UAV_<k+1>``: the visible fraction of the object's pixels in that image, or null when it does not
project into it), ``num_views_visible`` (UAVs that see it) and ``num_lidar_pts`` = the number of visible
pixels over all views (so tools that drop boxes without points drop the unseen ones).

``aircopred`` (Air-Co-Pred's, the dataset of DHD), under the output directory::

    trainval/v1.0-trainval/…json      (the same tables)
    trainval/samples/{UAV_<k>,LIDAR_TOP}/<scene>__<channel>__<timestamp>.{jpg,pcd.bin}
    trainval/sweeps/{UAV_<k>,LIDAR_TOP}/…  (one sweep per channel between keyframes)
    trainval/maps/<log token>.png     (1 m per pixel)
    trainval/splits.py                (DHD's form: train_detect, train_track, train, val, test = val,
                                       mini_train, mini_val)

The four UAVs are cameras of one virtual rig: one ego pose per sample, the same for every sample
(:data:`rsdfm.sim.uavs.RIG_TRANSLATION`, yaw :data:`~rsdfm.sim.uavs.RIG_YAW_DEG`), each UAV's placement
in ``calibrated_sensor``. Timestamps tick 10⁷ per second (keyframes 5·10⁶ apart, 2 Hz); a camera's stamp
is its sample's minus 2.3·10⁶, ``LIDAR_TOP``'s 10⁵ before that. A ``LIDAR_TOP`` point cloud (nuScenes'
float32 x, y, z, intensity, ring in the rig frame; width and height 0 in its row) holds one point at the
centre of every object a UAV sees, and ``num_lidar_pts`` counts it. Annotations have nuScenes' fields
only.

In both, boxes are in the world: translation = box centre, size = (w, l, h), rotation = yaw quaternion
(w, x, y, z); ``visibility_token`` is the nuScenes bin of the *largest* per-view fraction, i.e. how well the
best-placed UAV sees the object; the categories are nuScenes' names (``vehicle.car``,
``human.pedestrian.adult``, …).
"""

from __future__ import annotations

import hashlib
import itertools
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image

from rsdfm.data.tables import TABLES
from rsdfm.sim.uavs import RIG_TRANSLATION

VERSION = "v1.0-trainval"
LIDAR_CHANNEL = "LIDAR_TOP"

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


@dataclass(frozen=True)
class Layout:
    """What tells the two layouts apart (see the module docstring).

    Attributes:
        name: the ``rsdfm simulate --layout`` name.
        data_dir: the folder under the output directory that holds the tables and the data ("": itself).
        ticks_per_second: the timestamp unit.
        camera_delay, lidar_delay: ticks a keyframe camera's / the lidar's stamp lies before its sample's.
        lidar: whether there is a ``LIDAR_TOP`` channel.
        sweep_steps: simulation steps after a keyframe at which every channel records a sweep (None: no
            sweeps).
        shared_rig: one ego pose per sample (the rig) with the UAVs' placements in calibrated_sensor, or
            one per camera (each drone's body).
        extra_fields: our annotation fields (velocity, view_visibility, num_views_visible).
        split_file: ``splits.json`` or DHD's ``splits.py``.
        world_offset: (x, y) added to every world position written (the rig's place in the world).
        scene_name: the scene names' format, of the 1-based scene number.
        map_stride: raster cells (0.1 m) per pixel of the map images.
    """

    name: str
    data_dir: str
    ticks_per_second: int
    camera_delay: int
    lidar_delay: int
    lidar: bool
    sweep_steps: int | None
    shared_rig: bool
    extra_fields: bool
    split_file: str
    world_offset: tuple[float, float]
    scene_name: str
    map_stride: int

    @property
    def channel_folders(self) -> tuple[str, ...]:
        """The folders of the channels' files: keyframes, and sweeps where there are any."""
        return ("samples", "sweeps") if self.sweep_steps is not None else ("samples",)


RSDFM_LAYOUT = Layout(
    name="rsdfm",
    data_dir="",
    ticks_per_second=1_000_000,
    camera_delay=0,
    lidar_delay=0,
    lidar=False,
    sweep_steps=None,
    shared_rig=False,
    extra_fields=True,
    split_file="splits.json",
    world_offset=(0.0, 0.0),
    scene_name="scene-{:04d}",
    map_stride=5,
)
AIRCOPRED_LAYOUT = Layout(
    name="aircopred",
    data_dir="trainval",
    ticks_per_second=10_000_000,
    camera_delay=2_300_000,
    lidar_delay=2_400_000,
    lidar=True,
    sweep_steps=2,
    shared_rig=True,
    extra_fields=False,
    split_file="splits.py",
    world_offset=RIG_TRANSLATION[:2],
    scene_name="scene-0-{}",
    map_stride=10,
)
LAYOUTS = {layout.name: layout for layout in (RSDFM_LAYOUT, AIRCOPRED_LAYOUT)}


class NuScenesWriter:
    """Accumulates table rows scene by scene; ``close()`` writes the JSON tables and the split file.

    ``root`` is the output directory; the dataset goes into ``root / layout.data_dir``.
    """

    def __init__(self, root: Path, n_cameras: int, namespace: str, layout: Layout = RSDFM_LAYOUT) -> None:
        self.layout = layout
        self.root = root / layout.data_dir
        self.namespace = namespace
        self.tables: dict[str, list[dict]] = {name: [] for name in TABLES}
        self.splits: dict[str, list[str]] = {"train": [], "val": []}
        (self.root / VERSION).mkdir(parents=True, exist_ok=True)
        (self.root / "maps").mkdir(exist_ok=True)
        channels = [camera_channel(k) for k in range(n_cameras)] + ([LIDAR_CHANNEL] if layout.lidar else [])
        for folder in layout.channel_folders:
            for channel in channels:
                (self.root / folder / channel).mkdir(parents=True, exist_ok=True)
        for k in range(n_cameras):
            self.tables["sensor"].append(
                {"token": token(namespace, "sensor", k), "channel": camera_channel(k), "modality": "camera"}
            )
        if layout.lidar:
            self.tables["sensor"].append(
                {
                    "token": token(namespace, "sensor", LIDAR_CHANNEL),
                    "channel": LIDAR_CHANNEL,
                    "modality": "lidar",
                }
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

    def _world(self, translation: np.ndarray) -> list[float]:
        """A world position as written: shifted by the layout's world offset (none: as it is)."""
        if self.layout.world_offset == (0.0, 0.0):
            return np.asarray(translation, dtype=np.float64).tolist()
        x, y = self.layout.world_offset
        return [float(translation[0]) + x, float(translation[1]) + y, float(translation[2])]

    # --- per scene ------------------------------------------------------------------------------------

    def begin_scene(
        self, name: str, description: str, location: str, ground_preview: np.ndarray, split: str
    ) -> None:
        """Start scene ``name``; ``ground_preview`` is its map image (row 0 at the smallest y)."""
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
        self.prev_sample_data: dict[str, dict] = {}  # channel → its latest sample_data row
        self.annotations: dict[int, list[dict]] = {}  # agent id → its annotations in order
        self.agent_category: dict[int, str] = {}
        self.calibrated: dict[str, str] = {}
        self.splits[split].append(name)
        self.scene_description = description
        if self.layout.lidar:
            tok = token(self.namespace, "calibrated_sensor", self.scene_name, LIDAR_CHANNEL)
            self.calibrated[LIDAR_CHANNEL] = tok
            self.tables["calibrated_sensor"].append(
                {
                    "token": tok,
                    "sensor_token": token(self.namespace, "sensor", LIDAR_CHANNEL),
                    "translation": [0.0, 0.0, 0.0],
                    "rotation": [1.0, 0.0, 0.0, 0.0],
                    "camera_intrinsic": [],
                }
            )

    def add_calibration(self, camera: int, camera_to_body: np.ndarray, intrinsics: np.ndarray) -> None:
        from rsdfm.geometry import matrix_to_quaternion

        tok = token(self.namespace, "calibrated_sensor", self.scene_name, camera)
        self.calibrated[camera_channel(camera)] = tok
        self.tables["calibrated_sensor"].append(
            {
                "token": tok,
                "sensor_token": token(self.namespace, "sensor", camera),
                "translation": camera_to_body[:3, 3].tolist(),
                "rotation": matrix_to_quaternion(camera_to_body[:3, :3]).tolist(),
                "camera_intrinsic": intrinsics.tolist(),
            }
        )

    def add_sample(self, frame: int, timestamp: int) -> str:
        tok = token(self.namespace, "sample", self.scene_name, frame)
        if self.samples:
            self.samples[-1]["next"] = tok
        self.samples.append(
            {
                "token": tok,
                "timestamp": timestamp,
                "prev": self.samples[-1]["token"] if self.samples else "",
                "next": "",
                "scene_token": token(self.namespace, "scene", self.scene_name),
            }
        )
        return tok

    def add_ego_pose(self, key: tuple[Any, ...], timestamp: int, body_to_world: np.ndarray) -> str:
        """An ego pose row (body → world, translation shifted by the world offset); returns its token.
        ``key`` names it within the scene: (frame, camera) for a drone body, (frame,) for the rig."""
        from rsdfm.geometry import matrix_to_quaternion

        tok = token(self.namespace, "ego_pose", self.scene_name, *key)
        self.tables["ego_pose"].append(
            {
                "token": tok,
                "timestamp": timestamp,
                "translation": self._world(body_to_world[:3, 3]),
                "rotation": matrix_to_quaternion(body_to_world[:3, :3]).tolist(),
            }
        )
        return tok

    def _add_sample_data(
        self,
        key: tuple[Any, ...],
        channel: str,
        sample_token: str,
        ego_token: str,
        timestamp: int,
        filename: str,
        size: tuple[int, int],
        key_frame: bool,
    ) -> None:
        """A sample_data row of ``channel``, chained (prev / next) after the channel's previous one."""
        fileformat = filename.split(".", 1)[1]
        row = {
            "token": token(self.namespace, "sample_data", self.scene_name, *key),
            "sample_token": sample_token,
            "ego_pose_token": ego_token,
            "calibrated_sensor_token": self.calibrated[channel],
            "timestamp": timestamp,
            "fileformat": "pcd" if fileformat == "pcd.bin" else fileformat,
            "is_key_frame": key_frame,
            "height": size[1],
            "width": size[0],
            "filename": filename,
            "prev": "",
            "next": "",
        }
        previous = self.prev_sample_data.get(channel)
        if previous is not None:
            previous["next"], row["prev"] = row["token"], previous["token"]
        self.prev_sample_data[channel] = row
        self.tables["sample_data"].append(row)

    def _filename(self, channel: str, timestamp: int, key_frame: bool, extension: str) -> str:
        folder = "samples" if key_frame else "sweeps"
        return f"{folder}/{channel}/{self.scene_name}__{channel}__{timestamp}.{extension}"

    def add_view(
        self,
        sample_token: str,
        frame: int,
        camera: int,
        timestamp: int,
        ego_token: str,
        image: np.ndarray,
        depth: np.ndarray | None,
        jpeg_quality: int,
        key_frame: bool = True,
    ) -> None:
        """Camera ``camera``'s image at ``timestamp``: a keyframe of ``sample_token`` or a sweep before it."""
        channel = camera_channel(camera)
        filename = self._filename(channel, timestamp, key_frame, "jpg")
        Image.fromarray(image).save(self.root / filename, quality=jpeg_quality)
        if depth is not None:
            depth_dir = self.root / "depth" / channel
            depth_dir.mkdir(parents=True, exist_ok=True)
            centimetres = np.clip(np.round(depth * 100), 0, 65535).astype(np.uint16)
            Image.fromarray(centimetres).save(depth_dir / f"{Path(filename).stem}.png")
        key = (frame, camera) if key_frame else (frame, camera, "sweep")
        size = (int(image.shape[1]), int(image.shape[0]))
        self._add_sample_data(key, channel, sample_token, ego_token, timestamp, filename, size, key_frame)

    def add_lidar(
        self,
        sample_token: str,
        frame: int,
        timestamp: int,
        ego_token: str,
        points: np.ndarray,
        key_frame: bool,
    ) -> None:
        """``LIDAR_TOP``'s point cloud ``points [K, 3]`` (lidar frame) as nuScenes' float32 x, y, z,
        intensity, ring; width and height 0 in its row."""
        filename = self._filename(LIDAR_CHANNEL, timestamp, key_frame, "pcd.bin")
        cloud = np.zeros((len(points), 5), np.float32)
        cloud[:, :3] = points
        cloud.tofile(self.root / filename)
        key = (frame, LIDAR_CHANNEL) if key_frame else (frame, LIDAR_CHANNEL, "sweep")
        self._add_sample_data(
            key, LIDAR_CHANNEL, sample_token, ego_token, timestamp, filename, (0, 0), key_frame
        )

    def add_annotation(
        self,
        sample_token: str,
        agent_id: int,
        category: str,
        attribute: str,
        box: np.ndarray,
        view_visibility: list[float | None],
        num_views_visible: int,
        lidar_points: int,
    ) -> None:
        """``box``: x, y, z (centre), w, l, h, yaw, vx, vy in the (simulator's) world; ``lidar_points``:
        what ``num_lidar_pts`` says (see the module docstring)."""
        from rsdfm.geometry import yaw_to_quaternion

        seen = [f for f in view_visibility if f is not None]
        tok = token(self.namespace, "sample_annotation", sample_token, agent_id)
        self.agent_category[agent_id] = category
        row: dict[str, Any] = {
            "token": tok,
            "sample_token": sample_token,
            "instance_token": token(self.namespace, "instance", self.scene_name, agent_id),
            "visibility_token": visibility_token(max(seen) if seen else 0.0),
            "attribute_tokens": [token("attribute", attribute)],
            "translation": self._world(box[0:3]),
            "size": box[3:6].tolist(),
            "rotation": yaw_to_quaternion(float(box[6])).tolist(),
        }
        if self.layout.extra_fields:
            row["velocity"] = box[7:9].tolist()
        row.update({"prev": "", "next": "", "num_lidar_pts": int(lidar_points), "num_radar_pts": 0})
        if self.layout.extra_fields:
            row["num_views_visible"] = int(num_views_visible)
            row["view_visibility"] = [None if f is None else round(float(f), 4) for f in view_visibility]
        self.annotations.setdefault(agent_id, []).append(row)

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
        if self.layout.split_file == "splits.py":
            (self.root / "splits.py").write_text(dhd_splits_source(self.splits))
        else:
            with open(self.root / "splits.json", "w") as f:
                json.dump(self.splits, f, indent=1)


def dhd_splits_source(splits: dict[str, list[str]]) -> str:
    """A ``splits.py`` in the form DHD ships its split in (train 170 / val 30 / test = val / mini 4 + 2 on
    Air-Co-Pred): module-level lists, ``train`` the union of ``train_detect`` and ``train_track``."""
    train, val = splits["train"], splits["val"]
    lines = [
        '"""Scene splits in DHD\'s splits.py form (rsdfm reads it as data: it is never run)."""',
        "",
        f"train_detect = {train!r}",
        "",
        f"train_track = {train!r}",
        "",
        "train = list(sorted(set(train_detect + train_track)))",
        "",
        f"val = {val!r}",
        "",
        f"test = {val!r}",
        "",
        f"mini_train = {train[:4]!r}",
        "",
        f"mini_val = {val[:2]!r}",
    ]
    return "\n".join(lines) + "\n"
