"""Reading nuScenes-layout tables: ours (from `rsdfm simulate`) and Air-Co-Pred's "UAVs as cameras of one
sample" layout, which use the same tables.

:class:`NuScenesTables` finds the table folder (:func:`find_table_dir`: the folder given may hold the
``v1.0-*`` folder itself, as ours does, or hold the folder that does, as Air-Co-Pred's download root
holds ``trainval/``), loads every table once, indexes rows by token and checks that every reference
resolves, that every camera channel is calibrated and that each channel's chain of records stays in one
scene, so a broken dataset fails at load time with the file and the row named, not later in a worker.
It also assembles what the loader and the statistics both need: row poses, the camera channels, the
keyframe camera views of a sample, the pose of a shared rig and whether points project into a view's
image.

Camera poses are ``ego_pose ∘ calibrated_sensor`` of each camera's record, which serves both layouts:
ours has one ego pose per drone body (the calibration: the gimbal), Air-Co-Pred one per sample for the
whole rig (the calibrations: where each drone is on it).
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from rsdfm.errors import InputError
from rsdfm.geometry import quaternion_to_matrix, rigid_transform

REQUIRED_TABLES = (
    "scene",
    "sample",
    "sample_data",
    "calibrated_sensor",
    "ego_pose",
    "sensor",
    "sample_annotation",
    "instance",
    "category",
)
OPTIONAL_TABLES = ("attribute", "visibility", "log", "map")
#: Every table of the layout, in the order ``rsdfm simulate`` writes them.
TABLES = REQUIRED_TABLES + OPTIONAL_TABLES

# Foreign keys checked at load: (table, field, referenced table). Empty strings mean "none" (prev/next).
_REFERENCES = (
    ("scene", "first_sample_token", "sample"),
    ("scene", "last_sample_token", "sample"),
    ("sample", "scene_token", "scene"),
    ("sample", "prev", "sample"),
    ("sample", "next", "sample"),
    ("sample_data", "sample_token", "sample"),
    ("sample_data", "ego_pose_token", "ego_pose"),
    ("sample_data", "calibrated_sensor_token", "calibrated_sensor"),
    ("sample_data", "prev", "sample_data"),
    ("sample_data", "next", "sample_data"),
    ("calibrated_sensor", "sensor_token", "sensor"),
    ("sample_annotation", "sample_token", "sample"),
    ("sample_annotation", "instance_token", "instance"),
    ("sample_annotation", "prev", "sample_annotation"),
    ("sample_annotation", "next", "sample_annotation"),
    ("instance", "category_token", "category"),
    ("instance", "first_annotation_token", "sample_annotation"),
    ("instance", "last_annotation_token", "sample_annotation"),
)


def channel_sort_key(channel: str) -> tuple:
    """Natural order of channel names: UAV_2 before UAV_10, UAV_1_2 before UAV_2 (Air-Co-Pred's names)."""
    return tuple(int(part) if part.isdigit() else part for part in re.split(r"(\d+)", channel))


@dataclass(frozen=True)
class CameraView:
    """One keyframe camera image of a sample.

    ``cam_to_world`` [4, 4] (OpenCV camera → world) = ego pose ∘ calibrated sensor; ``intrinsics`` [3, 3]
    K of the stored image (pixel corners at integers, pixel (i, j) centred at (j + ½, i + ½); see
    :mod:`rsdfm.geometry`); ``size`` the stored ``(W, H)`` (0 where the table does not say).
    """

    channel: str
    sample_data: dict[str, Any]
    cam_to_world: np.ndarray
    intrinsics: np.ndarray
    size: tuple[int, int]


def find_table_dir(path: Path, version: str | None = None) -> Path:
    """The table folder of the dataset at ``path``: ``path/<version>`` or, without a version, its single
    ``v1.0-*``; where ``path`` holds none, the one a folder of it holds (Air-Co-Pred's download root
    holds ``trainval/v1.0-trainval``)."""
    if not path.is_dir():
        raise InputError(f"{path}: no such dataset directory")
    pattern = "v1.0-*" if version is None else version
    found = sorted(p for p in path.glob(pattern) if p.is_dir()) or sorted(
        p for p in path.glob(f"*/{pattern}") if p.is_dir()
    )
    if len(found) > 1:
        names = ", ".join(p.relative_to(path).as_posix() for p in found)
        raise InputError(
            f"{path}: several table directories ({names}); point --data at one or set data.version"
        )
    if not found:
        wanted = "a v1.0-* table directory" if version is None else f"table directory {version}"
        raise InputError(f"{path}: no {wanted} here or in a folder of it")
    return found[0]


class NuScenesTables:
    """All tables of one nuScenes-layout dataset, indexed by token."""

    def __init__(self, path: Path | str, version: str | None = None) -> None:
        self.table_dir = find_table_dir(Path(path), version)
        #: The dataset folder: the one holding the table folder, which file names are relative to.
        self.root = self.table_dir.parent
        self.tables: dict[str, list[dict[str, Any]]] = {}
        for name in REQUIRED_TABLES:
            self.tables[name] = self._read(name, required=True)
        for name in OPTIONAL_TABLES:
            self.tables[name] = self._read(name, required=False)
        self.by_token: dict[str, dict[str, dict[str, Any]]] = {}
        for name, rows in self.tables.items():
            index: dict[str, dict[str, Any]] = {}
            for i, row in enumerate(rows):
                tok = row.get("token")
                if not isinstance(tok, str):
                    raise InputError(f"{self.table_dir / (name + '.json')}: row {i} has no token")
                index[tok] = row
            self.by_token[name] = index
        self._check_references()
        self._check_calibrations()
        self._check_channel_chains()
        # Keyframe sample_data rows of each sample by modality (sweeps left out).
        self._keyframe_rows: dict[str, dict[str, list[dict[str, Any]]]] = {}
        for row in self.tables["sample_data"]:
            if row.get("is_key_frame", True):
                modality = self._sensor_of(row).get("modality", "camera")
                self._keyframe_rows.setdefault(row["sample_token"], {}).setdefault(modality, []).append(row)

    def _read(self, name: str, required: bool) -> list[dict[str, Any]]:
        path = self.table_dir / f"{name}.json"
        if not path.is_file():
            if required:
                raise InputError(f"{path}: missing table '{name}'")
            return []
        try:
            with open(path) as f:
                rows = json.load(f)
        except json.JSONDecodeError as exc:
            raise InputError(f"{path}: not valid JSON ({exc.msg} at line {exc.lineno})") from None
        if not isinstance(rows, list):
            raise InputError(f"{path}: expected a JSON list of rows")
        return rows

    def _check_references(self) -> None:
        for table, field, target in _REFERENCES:
            index = self.by_token[target]
            for row in self.tables[table]:
                ref = row.get(field, "")
                if ref == "" or ref is None:
                    if field in ("prev", "next"):
                        continue
                    raise InputError(
                        f"{self.table_dir / (table + '.json')}: {table} {row['token']} has no {field}"
                    )
                if ref not in index:
                    raise InputError(
                        f"{self.table_dir / (table + '.json')}: {table} {row['token']} refers to "
                        f"{field} {ref}, which is not in {target}.json"
                    )

    def _path(self, table: str) -> Path:
        return self.table_dir / f"{table}.json"

    def _check_calibrations(self) -> None:
        """Every camera channel has a calibrated_sensor row, and each of those a 3×3 intrinsic matrix."""
        cameras = {
            row["token"]: row["channel"]
            for row in self.tables["sensor"]
            if row.get("modality", "camera") == "camera"
        }
        calibrated = set()
        for calib in self.tables["calibrated_sensor"]:
            channel = cameras.get(calib["sensor_token"])
            if channel is None:
                continue
            calibrated.add(calib["sensor_token"])
            if np.shape(calib.get("camera_intrinsic") or []) != (3, 3):
                raise InputError(
                    f"{self._path('calibrated_sensor')}: calibrated_sensor {calib['token']} of camera "
                    f"channel {channel} has no 3×3 camera_intrinsic"
                )
        for sensor, channel in cameras.items():
            if sensor not in calibrated:
                raise InputError(
                    f"{self._path('calibrated_sensor')}: camera channel {channel} (sensor {sensor} of "
                    f"{self._path('sensor').name}) has no calibrated_sensor row"
                )

    def _check_channel_chains(self) -> None:
        """Each channel's records (keyframes and sweeps, chained by prev / next) stay in one scene: a record
        whose predecessor belongs to another scene puts a camera of its sample in the wrong scene."""
        rows = self.by_token["sample_data"]
        samples = self.by_token["sample"]
        for row in self.tables["sample_data"]:
            if not row.get("prev"):
                continue
            scene = samples[row["sample_token"]]["scene_token"]
            previous = rows[row["prev"]]
            other = samples[previous["sample_token"]]["scene_token"]
            if other != scene:
                channel = self._sensor_of(row)["channel"]
                raise InputError(
                    f"{self._path('sample_data')}: sample_data {row['token']} ({channel} of sample "
                    f"{row['sample_token']}, scene {self._scene_name(scene)}) follows sample_data "
                    f"{previous['token']} of scene {self._scene_name(other)}"
                )

    def _scene_name(self, scene_token: str) -> str:
        return str(self.get("scene", scene_token).get("name", scene_token))

    def get(self, table: str, tok: str) -> dict[str, Any]:
        """The row of ``table`` with token ``tok`` (InputError naming both when absent)."""
        try:
            return self.by_token[table][tok]
        except KeyError:
            raise InputError(f"{self.table_dir / (table + '.json')}: no {table} with token {tok}") from None

    def scene_samples(self, scene: dict[str, Any]) -> list[dict[str, Any]]:
        """The samples of a scene in time order, following ``next`` from the first sample."""
        samples, tok, seen = [], scene["first_sample_token"], set()
        while tok:
            if tok in seen:
                raise InputError(
                    f"{self.table_dir / 'sample.json'}: sample chain of scene {scene['token']} loops at {tok}"
                )
            seen.add(tok)
            sample = self.get("sample", tok)
            samples.append(sample)
            tok = sample.get("next", "")
        return samples

    def _sensor_of(self, sample_data: dict[str, Any]) -> dict[str, Any]:
        return self.get(
            "sensor", self.get("calibrated_sensor", sample_data["calibrated_sensor_token"])["sensor_token"]
        )

    @staticmethod
    def pose(row: dict[str, Any]) -> np.ndarray:
        """``[4, 4]`` transform of a row with ``rotation`` (w, x, y, z) and ``translation`` (an ego pose:
        body → world; a calibrated sensor: sensor → body)."""
        return rigid_transform(quaternion_to_matrix(row["rotation"]), row["translation"])

    def camera_channels(self) -> tuple[str, ...]:
        """The camera sensors' channels in natural order (UAV_1, UAV_2, …; lidar and radar left out).

        Index k of this tuple is the camera index of per-view annotation fields (``view_visibility``)."""
        channels = {
            row["channel"] for row in self.tables["sensor"] if row.get("modality", "camera") == "camera"
        }
        return tuple(sorted(channels, key=channel_sort_key))

    def rig_pose(self, sample_token: str) -> np.ndarray | None:
        """``[4, 4]`` rig → world of a sample whose cameras are on one rig: the ego pose of its
        ``LIDAR_TOP`` keyframe (the reference DHD's loader uses), else the one every camera view shares;
        None where the cameras have ego poses of their own (our layout: one per drone)."""
        rows = self._keyframe_rows.get(sample_token, {})
        lidar = [row for row in rows.get("lidar", []) if self._sensor_of(row)["channel"] == "LIDAR_TOP"]
        poses = {row["ego_pose_token"] for row in lidar} or {
            row["ego_pose_token"] for row in rows.get("camera", [])
        }
        if len(poses) != 1:
            return None
        return self.pose(self.get("ego_pose", poses.pop()))

    def camera_views(self, sample_token: str) -> dict[str, CameraView]:
        """The keyframe camera views of a sample by channel, in natural channel order."""
        views = {}
        for row in self._keyframe_rows.get(sample_token, {}).get("camera", []):
            calib = self.get("calibrated_sensor", row["calibrated_sensor_token"])
            channel = self._sensor_of(row)["channel"]
            views[channel] = CameraView(
                channel=channel,
                sample_data=row,
                cam_to_world=self.pose(self.get("ego_pose", row["ego_pose_token"])) @ self.pose(calib),
                intrinsics=np.asarray(calib["camera_intrinsic"], dtype=np.float64),
                size=(int(row.get("width", 0)), int(row.get("height", 0))),
            )
        return {channel: views[channel] for channel in sorted(views, key=channel_sort_key)}

    @staticmethod
    def centre_in_image(
        points_world: np.ndarray, cam_to_world: np.ndarray, intrinsics: np.ndarray, size: Any
    ) -> np.ndarray:
        """``[K]`` bool: which world points ``[K, 3]`` (box centres) lie in front of a camera and project
        into its stored image of ``size`` (W, H), i.e. into [0, W) × [0, H) with pixel corners at integers."""
        width, height = size
        homogeneous = np.concatenate([points_world, np.ones((len(points_world), 1))], axis=1)
        cam = homogeneous @ np.linalg.inv(cam_to_world).T
        z = cam[:, 2]
        uv = cam[:, :2] / np.maximum(z[:, None], 1e-6) @ intrinsics[:2, :2].T + intrinsics[:2, 2]
        return (z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < width) & (uv[:, 1] >= 0) & (uv[:, 1] < height)
