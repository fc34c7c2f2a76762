"""The multi-UAV dataset: one sample = one keyframe seen by every UAV camera.

:class:`AirCoDataset` reads a nuScenes-layout root (``rsdfm simulate`` output, or Air-Co-Pred's layout
where the UAVs are the cameras of one sample). Everything static is read once in ``__init__`` into plain
numpy arrays per scene (poses, intrinsics, image paths, annotations per frame), so ``__getitem__`` only
decodes images and rasterises the targets its tasks need, and the object pickles cheaply into DataLoader
workers. :func:`make_dataset` builds the dataset a run config describes.
"""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from rsdfm.data.config import TASKS, DataConfig, GridConfig, Task, label_of_category
from rsdfm.data.sample import PastFrames, PredictionTargets, Sample, SegmentationTargets
from rsdfm.data.tables import NuScenesTables
from rsdfm.data.targets import backward_flow, boxes_in_ground_frame, instance_maps, segmentation_targets
from rsdfm.errors import InputError, UsageError
from rsdfm.geometry import ground_pose_from_camera, quaternion_yaw

if TYPE_CHECKING:
    from rsdfm.config import RunConfig

SPLITS_FILE = "splits.json"
# `rsdfm simulate`'s default image size: its images are used as stored.
DEFAULT_IMAGE_SIZE = (352, 198)


@dataclass
class FrameAnnotations:
    """Annotations of one keyframe: ``track`` [K] (scene-local track index), ``boxes`` [K, 9] world,
    ``labels`` [K], ``num_views`` [K]."""

    track: np.ndarray
    boxes: np.ndarray
    labels: np.ndarray
    num_views: np.ndarray


@dataclass
class SceneRecord:
    """Static data of one scene: per frame F and camera N."""

    name: str
    token: str
    sample_tokens: list[str]
    timestamps_us: np.ndarray  # [F]
    image_paths: list[list[Path]]  # [F][N]
    intrinsics: np.ndarray  # [F, N, 3, 3] of the stored images
    image_sizes: np.ndarray  # [F, N, 2] stored (W, H)
    cam_to_world: np.ndarray  # [F, N, 4, 4]
    annotations: list[FrameAnnotations]


def read_splits(root: Path) -> dict[str, list[str]]:
    """Scene names per split from ``root/splits.json``."""
    path = root / SPLITS_FILE
    if not path.is_file():
        raise InputError(f"{path}: missing split file (use split='all' to read every scene)")
    try:
        with open(path) as f:
            splits = json.load(f)
    except json.JSONDecodeError as exc:
        raise InputError(f"{path}: not valid JSON ({exc.msg})") from None
    if not isinstance(splits, dict) or not all(isinstance(v, list) for v in splits.values()):
        raise InputError(f"{path}: expected {{split: [scene names]}}")
    return splits


def dataset_digest(root: Path) -> str:
    """SHA-256 over the tables of every ``v1.0-*`` directory of ``root`` and its ``splits.json`` (each
    named by its path under the root): what tells apart two datasets written at one path, since another
    simulation rewrites the tables (poses, calibrations, annotations, tokens). The images and the maps'
    rasters, named by the tables' tokens, are not read. Computed once per set of files as ``stat`` sees
    them (inode, size, modification and change times)."""
    files = sorted(path for path in [*root.glob("v1.0-*/*.json"), root / SPLITS_FILE] if path.is_file())
    listing = []
    for path in files:
        stat = path.stat()
        listing.append(
            (path.relative_to(root).as_posix(), stat.st_ino, stat.st_size, stat.st_mtime_ns, stat.st_ctime_ns)
        )
    return _digest_of(root.resolve(), tuple(listing))


@lru_cache(maxsize=8)
def _digest_of(root: Path, listing: tuple[tuple[str, int, int, int, int], ...]) -> str:
    digest = hashlib.sha256()
    for name, *_ in listing:
        digest.update(name.encode() + b"\0" + hashlib.sha256((root / name).read_bytes()).digest())
    return digest.hexdigest()


class AirCoDataset:
    """``dataset[i]`` → a :class:`~rsdfm.data.sample.Sample` (keyframe i of the split, scenes in order).

    Args:
        root: dataset root holding ``v1.0-*/`` tables and the image folders.
        split: "train", "val" (scene lists from ``splits.json``) or "all".
        config: horizons, target classes, visibility, cameras.
        grid: the BEV grid the targets are drawn on.
        image_size: ``(W, H)`` of the images the model sees; stored images are scaled to cover it and
            centre-cropped, and K is adjusted to match.
        tasks: which targets to build (see :mod:`rsdfm.data.sample`).
    """

    def __init__(
        self,
        root: Path | str,
        split: str = "train",
        config: DataConfig | None = None,
        *,
        grid: GridConfig | None = None,
        image_size: tuple[int, int] = DEFAULT_IMAGE_SIZE,
        tasks: tuple[Task, ...] = ("det",),
    ) -> None:
        unknown = sorted(set(tasks) - set(TASKS))
        if unknown:
            raise UsageError(f"unknown task {unknown[0]!r} (choose from {', '.join(TASKS)})")
        self.root = Path(root)
        self.config = config or DataConfig()
        self.grid = grid or GridConfig()
        self.image_size = image_size
        self.tasks = tasks
        self.segmentation_labels = self.config.segmentation_labels
        tables = NuScenesTables(self.root, self.config.version)
        # Samples never depend on the tables' row order: scenes by name (or the split's order), annotations
        # by token.
        scenes = sorted(tables.tables["scene"], key=lambda scene: (scene["name"], scene["token"]))
        if split != "all":
            splits = read_splits(self.root)
            if split not in splits:
                raise UsageError(f"{self.root / SPLITS_FILE}: no split '{split}' (have {sorted(splits)})")
            by_name = {s["name"]: s for s in scenes}
            missing = [n for n in splits[split] if n not in by_name]
            if missing:
                raise InputError(
                    f"{self.root / SPLITS_FILE}: split '{split}' names unknown scene {missing[0]}"
                )
            scenes = [by_name[n] for n in splits[split]]
        self.cameras = self._camera_channels(tables)
        self.scenes = [self._read_scene(tables, scene) for scene in scenes]
        self.index = [(s, f) for s, scene in enumerate(self.scenes) for f in range(len(scene.sample_tokens))]

    # --- static data ------------------------------------------------------------------------------

    def _camera_channels(self, tables: NuScenesTables) -> tuple[str, ...]:
        channels = tables.camera_channels()
        if self.config.cameras is None:
            if not channels:
                raise InputError(f"{tables.table_dir / 'sensor.json'}: no camera sensors")
            return tuple(channels)
        unknown = [c for c in self.config.cameras if c not in channels]
        if unknown:
            raise UsageError(
                f"camera {unknown[0]} not in {tables.table_dir / 'sensor.json'} (have {list(channels)})"
            )
        return tuple(self.config.cameras)

    def _read_scene(self, tables: NuScenesTables, scene: dict[str, Any]) -> SceneRecord:
        samples = tables.scene_samples(scene)
        sample_index = {s["token"]: i for i, s in enumerate(samples)}
        n_frames, n_cams = len(samples), len(self.cameras)
        intrinsics = np.zeros((n_frames, n_cams, 3, 3))
        cam_to_world = np.zeros((n_frames, n_cams, 4, 4))
        sizes = np.zeros((n_frames, n_cams, 2), np.int64)
        paths: list[list[Path]] = []
        for i, sample in enumerate(samples):
            views = tables.camera_views(sample["token"])
            frame_paths = []
            for k, channel in enumerate(self.cameras):
                view = views.get(channel)
                if view is None:
                    raise InputError(
                        f"{tables.table_dir / 'sample_data.json'}: sample {sample['token']} "
                        f"has no {channel} image"
                    )
                path = self.root / view.sample_data["filename"]
                if not path.is_file():
                    raise InputError(f"{path}: missing image of sample_data {view.sample_data['token']}")
                frame_paths.append(path)
                intrinsics[i, k] = view.intrinsics
                cam_to_world[i, k] = view.cam_to_world
                sizes[i, k] = view.size
            paths.append(frame_paths)
        annotations = self._read_annotations(tables, samples, sample_index)
        return SceneRecord(
            name=scene["name"],
            token=scene["token"],
            sample_tokens=[s["token"] for s in samples],
            timestamps_us=np.array([s["timestamp"] for s in samples], np.int64),
            image_paths=paths,
            intrinsics=intrinsics,
            image_sizes=sizes,
            cam_to_world=cam_to_world,
            annotations=annotations,
        )

    def _read_annotations(
        self, tables: NuScenesTables, samples: list[dict], sample_index: dict[str, int]
    ) -> list[FrameAnnotations]:
        per_frame: list[list[tuple[int, np.ndarray, int, int]]] = [[] for _ in samples]
        tracks: dict[str, int] = {}
        label_cache: dict[str, int | None] = {}
        timestamps = [s["timestamp"] for s in samples]
        for row in sorted(tables.tables["sample_annotation"], key=lambda annotation: annotation["token"]):
            i = sample_index.get(row["sample_token"])
            if i is None:
                continue
            instance = tables.get("instance", row["instance_token"])
            category = instance["category_token"]
            if category not in label_cache:
                label_cache[category] = label_of_category(tables.get("category", category)["name"])
            label = label_cache[category]
            if label is None:
                continue
            track = tracks.setdefault(row["instance_token"], len(tracks))
            velocity = row.get("velocity")
            if velocity is None or any(v is None or not math.isfinite(v) for v in velocity[:2]):
                velocity = self._finite_difference_velocity(tables, row, timestamps[i])
            w, length, h = row["size"]
            box = np.array(
                [*row["translation"], w, length, h, quaternion_yaw(row["rotation"]), *velocity[:2]]
            )
            views = row.get("num_views_visible", -1)  # −1: unknown, counted from the cameras on use
            per_frame[i].append((track, box, label, int(views)))
        out = []
        for rows in per_frame:
            if rows:
                track, boxes, labels, views = zip(*rows, strict=True)
                out.append(
                    FrameAnnotations(np.array(track), np.stack(boxes), np.array(labels), np.array(views))
                )
            else:
                out.append(
                    FrameAnnotations(
                        np.zeros(0, np.int64), np.zeros((0, 9)), np.zeros(0, np.int64), np.zeros(0, np.int64)
                    )
                )
        return out

    @staticmethod
    def _finite_difference_velocity(tables: NuScenesTables, row: dict, timestamp_us: int) -> list[float]:
        """Velocity from the neighbouring annotations of the track (as the nuScenes devkit computes it)."""
        prev = tables.get("sample_annotation", row["prev"]) if row.get("prev") else row
        nxt = tables.get("sample_annotation", row["next"]) if row.get("next") else row
        if prev is nxt:
            return [0.0, 0.0]
        t0 = tables.get("sample", prev["sample_token"])["timestamp"]
        t1 = tables.get("sample", nxt["sample_token"])["timestamp"]
        dt = (t1 - t0) * 1e-6
        if dt <= 0 or dt > 1.5:
            return [0.0, 0.0]
        return [
            (nxt["translation"][0] - prev["translation"][0]) / dt,
            (nxt["translation"][1] - prev["translation"][1]) / dt,
        ]

    # --- samples ----------------------------------------------------------------------------------

    def __len__(self) -> int:
        return len(self.index)

    def _visible(self, frame: FrameAnnotations, scene: SceneRecord, f: int) -> tuple[np.ndarray, np.ndarray]:
        """``(kept, views)``: mask of the annotations kept by ``min_views_visible`` and the number of UAVs
        that see each (datasets without our field: the cameras whose image holds the box centre)."""
        views = frame.num_views.copy()
        unknown = views < 0
        if unknown.any():
            views[unknown] = self._centre_in_views(frame.boxes[unknown], scene, f)
        return views >= self.config.min_views_visible, views

    @staticmethod
    def _centre_in_views(boxes: np.ndarray, scene: SceneRecord, f: int) -> np.ndarray:
        """Number of cameras whose image contains each box centre (for datasets without visibility)."""
        count = np.zeros(len(boxes), np.int64)
        for k in range(scene.cam_to_world.shape[1]):
            count += NuScenesTables.centre_in_image(
                boxes[:, :3], scene.cam_to_world[f, k], scene.intrinsics[f, k], scene.image_sizes[f, k]
            )
        return count

    def _load_image(self, path: Path) -> tuple[np.ndarray, np.ndarray]:
        """``([3, H, W] float32 in [0, 1], A [3, 3])`` with A mapping stored pixel coordinates to output
        pixel coordinates (the output K is A @ K): the image is scaled to cover the output size, then
        centre-cropped."""
        from PIL import Image

        out_w, out_h = self.image_size
        try:
            with Image.open(path) as stored:
                image = stored.convert("RGB")
                width, height = image.size
                scale = max(out_w / width, out_h / height)  # cover, then centre-crop
                new_w, new_h = max(out_w, round(width * scale)), max(out_h, round(height * scale))
                if (new_w, new_h) != (width, height):
                    image = image.resize((new_w, new_h), Image.Resampling.BILINEAR)
                left, top = (new_w - out_w) // 2, (new_h - out_h) // 2
                if (left, top, new_w, new_h) != (0, 0, out_w, out_h):
                    image = image.crop((left, top, left + out_w, top + out_h))
                array = np.asarray(image, dtype=np.float32) / 255.0
        except OSError as exc:
            raise InputError(f"{path}: cannot read image ({exc})") from None
        # Pixel corners at integers (rsdfm.geometry): PIL's resize maps u to s·u exactly and the crop
        # shifts by (left, top), so A = [diag(s) | −offset] is exact. K from the OpenCV centre convention
        # (pixel centres at integers, cx ≈ (W − 1)/2) would be off by ½(s − 1) px after the resize.
        adjust = np.array([[new_w / width, 0, -left], [0, new_h / height, -top], [0, 0, 1.0]])
        return np.ascontiguousarray(array.transpose(2, 0, 1)), adjust

    def _temporal_window(self, scene: SceneRecord, f: int, future: int) -> tuple[list[tuple], np.ndarray]:
        """Per step t of the window from ``past_frames`` before frame f to ``future`` after it: ``(tracks
        [K], boxes [K, 9] world, labels [K])`` of the segmentation classes, and ``time_valid`` [T] (False
        before the scene's first or after its last frame). An annotation enters at t once its track has
        been seen by ``min_views_visible`` UAVs at some step ≤ t of the window (as Fiery: once seen, a
        track stays while occluded)."""
        steps = range(f - self.config.past_frames, f + future + 1)
        time_valid = np.array([0 <= t < len(scene.sample_tokens) for t in steps])
        window: list[tuple] = []
        seen: set[int] = set()
        for t, valid in zip(steps, time_valid, strict=True):
            if not valid:
                window.append((np.zeros(0, np.int64), np.zeros((0, 9)), np.zeros(0, np.int64)))
                continue
            ann = scene.annotations[t]
            visible_t, _ = self._visible(ann, scene, t)
            seen.update(ann.track[visible_t].tolist())
            keep_t = np.isin(ann.track, list(seen)) & np.isin(ann.labels, self.segmentation_labels)
            window.append((ann.track[keep_t], ann.boxes[keep_t], ann.labels[keep_t]))
        return window, time_valid

    def _camera_inputs(self, scene: SceneRecord, f: int) -> dict[str, np.ndarray]:
        """The camera fields of frame f (as :class:`Sample` names them) as numpy arrays; the ground poses
        and altitudes in float64, as the targets are drawn from them (the tensors are float32)."""
        images, intrinsics = [], []
        for k, path in enumerate(scene.image_paths[f]):
            image, adjust = self._load_image(path)
            images.append(image)
            intrinsics.append(adjust @ scene.intrinsics[f, k])
        cam_to_world = scene.cam_to_world[f]
        poses, altitudes = zip(*(ground_pose_from_camera(c) for c in cam_to_world), strict=True)
        return {
            "images": np.stack(images),
            "intrinsics": np.stack(intrinsics),
            "cam_to_world": cam_to_world,
            "ground_pose": np.stack(poses),
            "altitude": np.array(altitudes),
        }

    def _past_frames(self, scene: SceneRecord, f: int) -> PastFrames:
        """The camera inputs of the ``past_frames`` keyframes before frame f, oldest first; one before the
        scene's first repeats the first (each keyframe read once) and is invalid."""
        import torch

        wanted = range(f - self.config.past_frames, f)
        frames = [max(t, 0) for t in wanted]
        inputs = {t: self._camera_inputs(scene, t) for t in set(frames)}
        return PastFrames(
            **{
                name: torch.from_numpy(np.stack([inputs[t][name] for t in frames]).astype(np.float32))
                for name in inputs[frames[0]]
            },
            valid=torch.tensor([t >= 0 for t in wanted]),
        )

    def __getitem__(self, i: int) -> Sample:
        import torch

        s, f = self.index[i]
        scene = self.scenes[s]
        camera = self._camera_inputs(scene, f)
        frame = scene.annotations[f]
        keep, views = self._visible(frame, scene, f)
        instance_targets = (
            self._instance_targets(scene, f, frame.track[keep], camera["ground_pose"])
            if {"seg", "pred"} & set(self.tasks)
            else {}
        )
        inputs: dict[str, Any] = {
            name: torch.from_numpy(value.astype(np.float32, copy=False)) for name, value in camera.items()
        }
        return Sample(
            **inputs,
            boxes=torch.from_numpy(frame.boxes[keep].astype(np.float32)),
            labels=torch.from_numpy(frame.labels[keep].astype(np.int64)),
            num_views_visible=torch.from_numpy(views[keep].astype(np.int64)),
            sample_token=scene.sample_tokens[f],
            scene_token=scene.token,
            timestamp_us=int(scene.timestamps_us[f]),
            past=self._past_frames(scene, f) if "pred" in self.tasks and self.config.past_frames else None,
            **instance_targets,
        )

    def _instance_targets(
        self, scene: SceneRecord, f: int, box_tracks: np.ndarray, ground_pose: np.ndarray
    ) -> dict[str, Any]:
        """``box_instance`` and the ``segmentation`` / ``prediction`` targets of the tasks asked for, for
        frame f seen from every UAV ground frame ``ground_pose [N, 3]``."""
        import torch

        cfg = self.config
        predict = "pred" in self.tasks
        window, time_valid = self._temporal_window(scene, f, cfg.future_frames if predict else 0)
        # Sample-local instance ids 1..K (same id for a track at every time and in every UAV).
        tracks = np.unique(np.concatenate([ids for ids, _, _ in window]))
        id_of_track = {int(t): n + 1 for n, t in enumerate(tracks)}
        semantic_of_id = np.zeros(len(tracks) + 1, np.int64)
        for track_ids, _, track_labels in window:
            for t, lab in zip(track_ids, track_labels, strict=True):
                semantic_of_id[id_of_track[int(t)]] = self.segmentation_labels.index(int(lab)) + 1
        # Segmentation alone needs the window's past only to know what was seen: rasterise the present.
        present = cfg.past_frames
        first = 0 if predict else present
        now = present - first
        grid = self.grid.long_grid
        frames_per_uav = [
            [
                (np.array([id_of_track[int(t)] for t in ids], np.int64), boxes_in_ground_frame(b, pose))
                for ids, b, _ in window[first:]
            ]
            for pose in ground_pose
        ]
        maps = [instance_maps(grid, frames, len(semantic_of_id)) for frames in frames_per_uav]

        def stacked(arrays: list[np.ndarray]) -> Any:
            return torch.from_numpy(np.stack(arrays))

        targets: dict[str, Any] = {
            "box_instance": torch.from_numpy(
                np.array([id_of_track.get(int(t), 0) for t in box_tracks], np.int64)
            )
        }
        if "seg" in self.tasks:
            present_maps = [
                segmentation_targets(
                    grid, instance[now], centres[now], frames[now][0], cfg.centerness_sigma, semantic_of_id
                )
                for (instance, centres), frames in zip(maps, frames_per_uav, strict=True)
            ]
            targets["segmentation"] = SegmentationTargets(
                instance=stacked([instance[now] for instance, _ in maps]),
                semantic=stacked([m["semantic"] for m in present_maps]),
                centerness=stacked([m["centerness"] for m in present_maps]),
                offset=stacked([m["offset"] for m in present_maps]),
            )
        if predict:
            targets["prediction"] = PredictionTargets(
                instance=stacked([instance for instance, _ in maps]),
                flow=stacked([backward_flow(instance, centres) for instance, centres in maps]),
                time_valid=torch.from_numpy(time_valid),
            )
        return targets


def make_dataset(config: RunConfig, root: Path | str, split: str) -> AirCoDataset:
    """The dataset split a run trains or evaluates on: its grid, its encoder's image size, its tasks."""
    if not Path(root).is_dir():
        raise InputError(f"dataset directory {root} does not exist")
    return AirCoDataset(
        root,
        split,
        config.data,
        grid=config.grid,
        image_size=config.model.encoder.image_size,
        tasks=config.model.tasks,
    )
