"""The multi-UAV dataset: one sample = one keyframe seen by every UAV camera.

:class:`AirCoDataset` reads a nuScenes-layout dataset (``rsdfm simulate`` output, or Air-Co-Pred's layout
where the UAVs are the cameras of one rig): the folder given may be the one holding ``v1.0-*`` or, as
Air-Co-Pred's download root, the one above it (:func:`~rsdfm.data.tables.find_table_dir`). Everything
static is read once in ``__init__`` into plain numpy arrays per scene (poses, intrinsics, image paths,
annotations per frame) and every image's header is checked, so that a broken dataset fails before a
command writes anything, ``__getitem__`` only decodes images and rasterises the targets its tasks need,
and the object pickles cheaply into DataLoader workers. :func:`make_dataset` builds the dataset a run
config describes.

What it read and inferred (the table folder, the split file, the keyframe interval, the categories the
config leaves unmapped) goes to the ``rsdfm.data`` logger at INFO, one line each; the CLI prints them.
"""

from __future__ import annotations

import itertools
import logging
import math
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from rsdfm.data.config import (
    KEYFRAME_INTERVAL_RANGE,
    TASKS,
    TIMESTAMP_UNITS,
    DataConfig,
    GridConfig,
    Task,
    map_category,
)
from rsdfm.data.sample import (
    KEYFRAME_ARRAYS,
    Keyframe,
    PastFrames,
    PredictionTargets,
    Sample,
    SegmentationTargets,
)
from rsdfm.data.splits import SPLITS_JSON, find_splits, missing_split_message
from rsdfm.data.tables import NuScenesTables
from rsdfm.data.targets import (
    backward_flow,
    boxes_in_ground_frame,
    instance_maps,
    refine_tracks,
    segmentation_targets,
)
from rsdfm.errors import InputError, UsageError
from rsdfm.geometry import BevGrid, box_corners_xy, ground_pose_from_camera, quaternion_yaw

if TYPE_CHECKING:
    from rsdfm.config import RunConfig

SPLITS_FILE = SPLITS_JSON
# `rsdfm simulate`'s default image size: its images are used as stored.
DEFAULT_IMAGE_SIZE = (352, 198)
# A DHD visibility token at or above this is an annotation seen (over 40 % of it visible).
DHD_VISIBLE_TOKEN = 2

log = logging.getLogger(__name__)


@dataclass
class FrameAnnotations:
    """Annotations of one keyframe: ``track`` [K] (scene-local track index), ``boxes`` [K, 9] world,
    ``labels`` [K], ``num_views`` [K] (−1: unknown), ``visibility`` [K] (the nuScenes visibility token
    1–4, −1 where the row has none)."""

    track: np.ndarray
    boxes: np.ndarray
    labels: np.ndarray
    num_views: np.ndarray
    visibility: np.ndarray


@dataclass
class SceneRecord:
    """Static data of one scene: per frame F and camera N."""

    name: str
    token: str
    sample_tokens: list[str]
    timestamps_us: np.ndarray  # [F] microseconds (from the tables' unit)
    image_paths: list[list[Path]]  # [F][N]
    image_tokens: list[list[str]]  # [F][N] their sample_data rows
    intrinsics: np.ndarray  # [F, N, 3, 3] of the stored images
    image_sizes: np.ndarray  # [F, N, 2] stored (W, H)
    cam_to_world: np.ndarray  # [F, N, 4, 4]
    rig_to_world: np.ndarray | None  # [F, 4, 4] the shared rig (None: the cameras have no common one)
    annotations: list[FrameAnnotations]


class AirCoDataset:
    """``dataset[i]`` → a :class:`~rsdfm.data.sample.Sample` (keyframe i of the split, scenes in order).

    Args:
        root: the dataset folder (holding ``v1.0-*/``) or a folder holding it (Air-Co-Pred's download
            root); image file names are relative to the dataset folder (:attr:`root`).
        split: a split of the dataset's split file (``train``, ``val``, …; see
            :mod:`rsdfm.data.splits`) or "all" (every scene).
        config: horizons, target classes, visibility, categories, timestamps, cameras, crop.
        grid: the BEV grid the targets are drawn on.
        image_size: ``(W, H)`` of the images the model sees; stored images are scaled and cropped to it
            (``config.image_crop``), and K is adjusted to match.
        tasks: which targets to build (see :mod:`rsdfm.data.sample`).

    Attributes:
        root: the dataset folder; ``table_dir``: its table folder; ``split_file``: where the split came
            from (None for "all"); ``keyframe_interval_s``: the median keyframe step in seconds;
        unmapped_categories: annotations per category name that ``config.category_map`` left unmapped
            (in the split's scenes).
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
        self.config = config or DataConfig()
        self.grid = grid or GridConfig()
        self.image_size = image_size
        self.tasks = tasks
        self.segmentation_labels = self.config.segmentation_labels
        tables = NuScenesTables(root, self.config.version)
        self.root, self.table_dir = tables.root, tables.table_dir
        # Samples never depend on the tables' row order: scenes by name (or the split's order), annotations
        # by token.
        scenes = sorted(tables.tables["scene"], key=lambda scene: (scene["name"], scene["token"]))
        self.split_file: Path | None = None
        if split != "all":
            scenes = self._split_scenes(Path(root), scenes, split)
        self.cameras = self._camera_channels(tables)
        self.seconds_per_tick, self.keyframe_interval_s, unit = self._timestamp_unit(tables, scenes)
        self.unmapped_categories: Counter[str] = Counter()
        self.scenes = [self._read_scene(tables, scene) for scene in scenes]
        self.index = [(s, f) for s, scene in enumerate(self.scenes) for f in range(len(scene.sample_tokens))]
        for width, height in {
            tuple(size) for scene in self.scenes for size in scene.image_sizes.reshape(-1, 2)
        }:
            self.crop_of(int(width), int(height))  # a crop that does not fit fails here, not in a worker
        self._report(split, unit)

    def _split_scenes(self, given: Path, scenes: list[dict[str, Any]], split: str) -> list[dict[str, Any]]:
        """The scenes of ``split``, in the split file's order."""
        split_file = None if self.config.split_file is None else Path(self.config.split_file)
        found = find_splits((given, self.root), split_file)
        if found is None:
            raise InputError(missing_split_message(given, self.table_dir))
        self.split_file, splits = found
        if split not in splits:
            raise UsageError(f"{self.split_file}: no split '{split}' (have {sorted(splits)})")
        by_name = {s["name"]: s for s in scenes}
        missing = [n for n in splits[split] if n not in by_name]
        if missing:
            raise InputError(f"{self.split_file}: split '{split}' names unknown scene {missing[0]}")
        return [by_name[n] for n in splits[split]]

    def _timestamp_unit(
        self, tables: NuScenesTables, scenes: list[dict[str, Any]]
    ) -> tuple[float, float, str]:
        """``(seconds per tick, keyframe interval in seconds, where the unit came from)`` of the tables'
        timestamps: the configured unit, or (``auto``) the first of :data:`TIMESTAMP_UNITS` under which
        the median keyframe step is a plausible keyframe interval."""
        steps = [
            b["timestamp"] - a["timestamp"]
            for scene in scenes
            for a, b in itertools.pairwise(tables.scene_samples(scene))
        ]
        median = float(np.median(steps)) if steps else 0.0
        if self.config.timestamp_unit != "auto":
            tick = TIMESTAMP_UNITS[self.config.timestamp_unit]
            return tick, median * tick, f"data.timestamp_unit {self.config.timestamp_unit}"
        if not steps:  # one keyframe per scene: nothing to infer from, nuScenes' microseconds
            return TIMESTAMP_UNITS["us"], 0.0, "no keyframe step to infer from: µs, as nuScenes"
        low, high = KEYFRAME_INTERVAL_RANGE
        for unit, tick in TIMESTAMP_UNITS.items():
            if low <= median * tick <= high:
                return (
                    tick,
                    median * tick,
                    f"inferred: {unit} ticks, from a median keyframe step of {median:.0f}",
                )
        raise InputError(
            f"{tables.table_dir / 'sample.json'}: keyframes are {median:.0f} timestamp units apart, which no "
            f"unit of {', '.join(TIMESTAMP_UNITS)} makes {low:g}–{high:g} s; set data.timestamp_unit"
        )

    def _report(self, split: str, unit: str) -> None:
        """One line each: what was read, the keyframe interval (``unit``: where its unit came from), the
        categories left unmapped."""
        cfg = self.config
        samples = len(self.index)
        source = "every scene" if self.split_file is None else f"split '{split}' of {self.split_file}"
        log.info(
            f"read {self.table_dir}: {len(self.scenes)} scenes ({source}), {samples} samples, "
            f"{len(self.cameras)} UAV cameras ({', '.join(self.cameras)})"
        )
        dt = self.keyframe_interval_s
        log.info(
            f"keyframes every {dt:g} s ({unit}): {cfg.past_frames} past keyframes = "
            f"{cfg.past_frames * dt:g} s, {cfg.future_frames} future = {cfg.future_frames * dt:g} s"
        )
        if self.unmapped_categories:
            counts = ", ".join(f"{name} {n}" for name, n in sorted(self.unmapped_categories.items()))
            log.info(f"categories no data.category_map pattern matches, left out of {source}: {counts}")

    def complete_windows(self) -> list[int]:
        """Indices of the samples whose whole window (``past_frames`` before, ``future_frames`` after)
        lies in their scene: the samples DHD evaluates."""
        past, future = self.config.past_frames, self.config.future_frames
        return [
            i
            for i, (s, f) in enumerate(self.index)
            if f - past >= 0 and f + future < len(self.scenes[s].sample_tokens)
        ]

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
        tokens: list[list[str]] = []
        rigs = [tables.rig_pose(sample["token"]) for sample in samples]
        for i, sample in enumerate(samples):
            views = tables.camera_views(sample["token"])
            frame_paths, frame_tokens = [], []
            for k, channel in enumerate(self.cameras):
                view = views.get(channel)
                if view is None:
                    raise InputError(
                        f"{tables.table_dir / 'sample_data.json'}: sample {sample['token']} "
                        f"has no {channel} image"
                    )
                path = self.root / view.sample_data["filename"]
                frame_paths.append(path)
                frame_tokens.append(view.sample_data["token"])
                intrinsics[i, k] = view.intrinsics
                cam_to_world[i, k] = view.cam_to_world
                sizes[i, k] = self._checked_size(path, view.sample_data["token"], view.size)
            paths.append(frame_paths)
            tokens.append(frame_tokens)
        annotations = self._read_annotations(tables, samples, sample_index)
        return SceneRecord(
            name=scene["name"],
            token=scene["token"],
            sample_tokens=[s["token"] for s in samples],
            timestamps_us=np.array([self._microseconds(s["timestamp"]) for s in samples], np.int64),
            image_paths=paths,
            image_tokens=tokens,
            intrinsics=intrinsics,
            image_sizes=sizes,
            cam_to_world=cam_to_world,
            rig_to_world=None if any(r is None for r in rigs) else np.stack(rigs),  # type: ignore[arg-type]
            annotations=annotations,
        )

    def _microseconds(self, timestamp: int) -> int:
        """A timestamp of the tables in microseconds (microsecond stamps exactly as they are)."""
        if self.seconds_per_tick == TIMESTAMP_UNITS["us"]:
            return int(timestamp)
        return round(timestamp * self.seconds_per_tick * 1e6)

    @staticmethod
    def _checked_size(path: Path, sample_data: str, size: tuple[int, int]) -> tuple[int, int]:
        """The stored ``(W, H)`` of an image, from its header (which also proves it is there and readable);
        InputError naming the file and its sample_data row when it is missing, unreadable or not the size
        its row says."""
        from PIL import Image

        if not path.is_file():
            raise InputError(f"{path}: missing image of sample_data {sample_data}")
        try:
            with Image.open(path) as image:
                stored = image.size
        except OSError as exc:
            raise InputError(f"{path}: cannot read the image of sample_data {sample_data} ({exc})") from None
        if size != (0, 0) and tuple(size) != stored:
            raise InputError(
                f"{path}: the image is {stored[0]}×{stored[1]}, sample_data {sample_data} says "
                f"{size[0]}×{size[1]}"
            )
        return stored

    def _read_annotations(
        self, tables: NuScenesTables, samples: list[dict], sample_index: dict[str, int]
    ) -> list[FrameAnnotations]:
        per_frame: list[list[tuple[int, np.ndarray, int, int, int]]] = [[] for _ in samples]
        tracks: dict[str, int] = {}
        label_cache: dict[str, tuple[str, bool, int | None]] = {}
        timestamps = [s["timestamp"] for s in samples]
        for row in sorted(tables.tables["sample_annotation"], key=lambda annotation: annotation["token"]):
            i = sample_index.get(row["sample_token"])
            if i is None:
                continue
            instance = tables.get("instance", row["instance_token"])
            category = instance["category_token"]
            if category not in label_cache:
                name = tables.get("category", category)["name"]
                label_cache[category] = (name, *map_category(name, self.config.category_map))
            name, mapped, label = label_cache[category]
            if not mapped:
                self.unmapped_categories[name] += 1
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
            visibility = int(row.get("visibility_token") or -1)
            per_frame[i].append((track, box, label, int(views), visibility))
        if self.config.visibility == "dhd" and any(v < 0 for rows in per_frame for *_, v in rows):
            raise InputError(
                f"{tables.table_dir / 'sample_annotation.json'}: annotations without a visibility_token "
                "(data.visibility: dhd reads it)"
            )
        out = []
        for rows in per_frame:
            if rows:
                track, boxes, labels, views, visibility = zip(*rows, strict=True)
                out.append(
                    FrameAnnotations(
                        np.array(track),
                        np.stack(boxes),
                        np.array(labels),
                        np.array(views),
                        np.array(visibility),
                    )
                )
            else:
                empty = np.zeros(0, np.int64)
                out.append(FrameAnnotations(empty, np.zeros((0, 9)), empty, empty, empty))
        return out

    def _finite_difference_velocity(self, tables: NuScenesTables, row: dict, timestamp: int) -> list[float]:
        """Velocity from the neighbouring annotations of the track (as the nuScenes devkit computes it,
        neighbours more than 3 keyframes apart giving none), in m/s at the tables' timestamp unit."""
        prev = tables.get("sample_annotation", row["prev"]) if row.get("prev") else row
        nxt = tables.get("sample_annotation", row["next"]) if row.get("next") else row
        if prev is nxt:
            return [0.0, 0.0]
        t0 = tables.get("sample", prev["sample_token"])["timestamp"]
        t1 = tables.get("sample", nxt["sample_token"])["timestamp"]
        dt = (t1 - t0) * self.seconds_per_tick
        if dt <= 0 or dt > 3 * self.keyframe_interval_s:
            return [0.0, 0.0]
        return [
            (nxt["translation"][0] - prev["translation"][0]) / dt,
            (nxt["translation"][1] - prev["translation"][1]) / dt,
        ]

    # --- samples ----------------------------------------------------------------------------------

    def __len__(self) -> int:
        return len(self.index)

    def _views(self, frame: FrameAnnotations, scene: SceneRecord, f: int) -> np.ndarray:
        """The number of UAVs that see each annotation of frame f (datasets without our field: the
        cameras whose image holds the box centre)."""
        views = frame.num_views.copy()
        unknown = views < 0
        if unknown.any():
            views[unknown] = self._centre_in_views(frame.boxes[unknown], scene, f)
        return views

    def _seen(self, scene: SceneRecord, steps: range) -> Iterator[tuple[int, np.ndarray]]:
        """``(t, seen [K_t])`` for each frame t of ``steps`` in the scene, in order: which annotations of
        frame t count as seen under ``data.visibility`` (``any_view``: by ``min_views_visible``; ``dhd``:
        a visibility token of 2–4, or a track seen at an earlier step of ``steps``)."""
        seen_tracks: set[int] = set()
        for t in steps:
            if not 0 <= t < len(scene.sample_tokens):
                continue
            ann = scene.annotations[t]
            if self.config.visibility == "dhd":
                seen = (ann.visibility >= DHD_VISIBLE_TOKEN) | np.isin(ann.track, list(seen_tracks))
                seen_tracks.update(ann.track[seen].tolist())
            else:
                seen = self._views(ann, scene, t) >= self.config.min_views_visible
            yield t, seen

    def _present_seen(self, scene: SceneRecord, f: int) -> np.ndarray:
        """Which annotations of frame f count as seen, over the window's past (``dhd``) or alone."""
        first = f - self.config.past_frames if self.config.visibility == "dhd" else f
        *_, (_, seen) = self._seen(scene, range(first, f + 1))
        return seen

    @staticmethod
    def _centre_in_views(boxes: np.ndarray, scene: SceneRecord, f: int) -> np.ndarray:
        """Number of cameras whose image contains each box centre (for datasets without visibility)."""
        count = np.zeros(len(boxes), np.int64)
        for k in range(scene.cam_to_world.shape[1]):
            count += NuScenesTables.centre_in_image(
                boxes[:, :3], scene.cam_to_world[f, k], scene.intrinsics[f, k], scene.image_sizes[f, k]
            )
        return count

    def _load_image(self, path: Path, sample_data: str) -> tuple[np.ndarray, np.ndarray]:
        """``([3, H, W] float32 in [0, 1], A [3, 3])`` with A mapping stored pixel coordinates to output
        pixel coordinates (the output K is A @ K): the image scaled and cropped to the output size as
        ``data.image_crop`` says."""
        from PIL import Image

        out_w, out_h = self.image_size
        try:
            with Image.open(path) as stored:
                image = stored.convert("RGB")
                width, height = image.size
                (new_w, new_h), (left, top) = self.crop_of(width, height)
                if (new_w, new_h) != (width, height):
                    image = image.resize((new_w, new_h), Image.Resampling.BILINEAR)
                if (left, top, new_w, new_h) != (0, 0, out_w, out_h):
                    image = image.crop((left, top, left + out_w, top + out_h))
                array = np.asarray(image, dtype=np.float32) / 255.0
        except OSError as exc:
            raise InputError(f"{path}: cannot read the image of sample_data {sample_data} ({exc})") from None
        # Pixel corners at integers (rsdfm.geometry): PIL's resize maps u to s·u exactly and the crop
        # shifts by (left, top), so A = [diag(s) | −offset] is exact. K from the OpenCV centre convention
        # (pixel centres at integers, cx ≈ (W − 1)/2) would be off by ½(s − 1) px after the resize.
        adjust = np.array([[new_w / width, 0, -left], [0, new_h / height, -top], [0, 0, 1.0]])
        return np.ascontiguousarray(array.transpose(2, 0, 1)), adjust

    def crop_of(self, width: int, height: int) -> tuple[tuple[int, int], tuple[int, int]]:
        """``((resized W, H), (left, top))``: how a stored ``width × height`` image becomes the model's
        input (``data.image_crop``; UsageError where ``crop_top`` leaves too few rows)."""
        out_w, out_h = self.image_size
        if self.config.image_crop == "none":
            return (out_w, out_h), (0, 0)
        scale = max(out_w / width, out_h / height)  # cover, then crop
        new_w, new_h = max(out_w, round(width * scale)), max(out_h, round(height * scale))
        left = (new_w - out_w) // 2
        if self.config.image_crop == "centre":
            return (new_w, new_h), (left, (new_h - out_h) // 2)
        top = new_h - out_h if self.config.crop_top is None else self.config.crop_top
        if top + out_h > new_h:
            raise UsageError(
                f"data.crop_top={top} leaves fewer than {out_h} rows of {width}×{height} images scaled to "
                f"{new_w}×{new_h} (at most {new_h - out_h})"
            )
        return (new_w, new_h), (left, top)

    def _temporal_window(self, scene: SceneRecord, f: int, future: int) -> tuple[list[tuple], np.ndarray]:
        """Per step t of the window from ``past_frames`` before frame f to ``future`` after it: ``(tracks
        [K], boxes [K, 9] world, labels [K])`` of the segmentation classes, and ``time_valid`` [T] (False
        before the scene's first or after its last frame). An annotation enters at t once its track has
        been seen (``data.visibility``) at some step ≤ t of the window (as Fiery: once seen, a track
        stays while occluded); with ``dhd``, after the present only tracks seen up to it (PowerBEV, DHD).
        With ``data.refine_tracks``, DHD's repair of the tracks follows (:func:`refine_tracks`)."""
        steps = range(f - self.config.past_frames, f + future + 1)
        time_valid = np.array([0 <= t < len(scene.sample_tokens) for t in steps])
        empty = (np.zeros(0, np.int64), np.zeros((0, 9)), np.zeros(0, np.int64))
        window: list[tuple] = [empty] * len(steps)
        seen: set[int] = set()
        seen_by_present: set[int] = set()
        for t, visible_t in self._seen(scene, steps):
            ann = scene.annotations[t]
            seen.update(ann.track[visible_t].tolist())
            keep_t = np.isin(ann.track, list(seen)) & np.isin(ann.labels, self.segmentation_labels)
            if t > f and self.config.visibility == "dhd":
                keep_t &= np.isin(ann.track, list(seen_by_present))
            if t == f:
                seen_by_present = set(seen)
            window[t - steps.start] = (ann.track[keep_t], ann.boxes[keep_t], ann.labels[keep_t])
        if self.config.refine_tracks:
            window = refine_tracks(window, time_valid)
        return window, time_valid

    def _camera_inputs(self, scene: SceneRecord, f: int) -> dict[str, np.ndarray]:
        """The camera fields of frame f (as :class:`Sample` names them) as numpy arrays; the ground poses
        and altitudes in float64, as the targets are drawn from them (the tensors are float32)."""
        images, intrinsics = [], []
        for k, path in enumerate(scene.image_paths[f]):
            image, adjust = self._load_image(path, scene.image_tokens[f][k])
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

    def keyframe(self, i: int) -> Keyframe:
        """Sample i's camera inputs and annotations as numpy arrays, without its targets (no torch)."""
        s, f = self.index[i]
        scene = self.scenes[s]
        return self._keyframe(scene, f, self._camera_inputs(scene, f), self._present_seen(scene, f))

    def _keyframe(
        self, scene: SceneRecord, f: int, camera: dict[str, np.ndarray], keep: np.ndarray
    ) -> Keyframe:
        """The :class:`Keyframe` of frame f from its camera inputs and its annotations that are seen
        (``keep``)."""
        frame = scene.annotations[f]
        return Keyframe(
            **{name: value.astype(np.float32, copy=False) for name, value in camera.items()},
            boxes=frame.boxes[keep].astype(np.float32),
            labels=frame.labels[keep].astype(np.int64),
            num_views_visible=self._views(frame, scene, f)[keep].astype(np.int64),
            sample_token=scene.sample_tokens[f],
            scene_token=scene.token,
            timestamp_us=int(scene.timestamps_us[f]),
        )

    def __getitem__(self, i: int) -> Sample:
        import torch

        s, f = self.index[i]
        scene = self.scenes[s]
        camera = self._camera_inputs(scene, f)
        keep = self._present_seen(scene, f)
        keyframe = self._keyframe(scene, f, camera, keep)
        instance_targets = (
            self._instance_targets(scene, f, scene.annotations[f].track[keep], camera["ground_pose"])
            if {"seg", "pred"} & set(self.tasks)
            else {}
        )
        tensors: dict[str, Any] = {
            name: torch.from_numpy(getattr(keyframe, name)) for name in KEYFRAME_ARRAYS
        }
        return Sample(
            **tensors,
            sample_token=keyframe.sample_token,
            scene_token=keyframe.scene_token,
            timestamp_us=keyframe.timestamp_us,
            past=self._past_frames(scene, f) if "pred" in self.tasks and self.config.past_frames else None,
            **instance_targets,
        )

    def rig_pose(self, i: int) -> np.ndarray | None:
        """SE(2) pose ``(x, y, yaw)`` of sample i's rig (its ``LIDAR_TOP`` ego pose, or the ego pose its
        cameras share), flattened to its yaw as DHD's loader does; None where the cameras have no common
        one (our layout)."""
        s, f = self.index[i]
        rig = self.scenes[s].rig_to_world
        if rig is None:
            return None
        return np.array([rig[f, 0, 3], rig[f, 1, 3], math.atan2(rig[f, 1, 0], rig[f, 0, 0])])

    def rig_targets(self, i: int, grid: BevGrid) -> dict[str, np.ndarray]:
        """DHD's GT of sample i in its rig frame (:meth:`rig_pose`) on ``grid``.

        The window's tracks as the instance targets have them (``data.visibility``,
        ``data.refine_tracks``), drawn as DHD's loader draws them: a box only where it lies wholly inside
        the grid, and after the present only a track drawn at or before it.

        Returns:
            ``instance [F + 1, Y, X]`` int64 ids (0 background) of the present and future keyframes,
            ``semantic [Y, X]`` int64 of the present (1 + index in ``data.segmentation_classes``),
            ``valid [F + 1]`` bool (False past the scene's end) and the rig's ``pose`` (x, y, yaw); maps
            ``[..., Y, X]`` on ``grid``, rows along the rig's y as every BEV map of rsdfm (DHD's own
            layout is their transpose).
        """
        pose = self.rig_pose(i)
        if pose is None:
            raise UsageError(f"{self.table_dir}: its cameras share no rig (a LIDAR_TOP or one ego pose)")
        s, f = self.index[i]
        window, time_valid = self._temporal_window(self.scenes[s], f, self.config.future_frames)
        present = self.config.past_frames
        drawn: set[int] = set()
        steps: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
        for t, (tracks, boxes, labels) in enumerate(window):
            rig_boxes = boxes_in_ground_frame(boxes, pose)
            corners = box_corners_xy(rig_boxes[:, :2], rig_boxes[:, 4], rig_boxes[:, 3], rig_boxes[:, 6])
            inside = (
                (corners[..., 0] >= grid.x_min).all(axis=1)
                & (corners[..., 0] <= grid.x_max).all(axis=1)
                & (corners[..., 1] >= grid.y_min).all(axis=1)
                & (corners[..., 1] <= grid.y_max).all(axis=1)
            )
            if t > present:
                inside &= np.isin(tracks, list(drawn))
            else:
                drawn.update(tracks[inside].tolist())
            steps.append((tracks[inside], rig_boxes[inside], labels[inside]))
        ids = {track: n + 1 for n, track in enumerate(sorted(drawn))}
        semantic_of_id = np.zeros(len(ids) + 1, np.int64)
        frames = []
        for tracks, boxes, labels in steps[present:]:
            frame_ids = np.array([ids[int(track)] for track in tracks], np.int64)
            semantic_of_id[frame_ids] = [self.segmentation_labels.index(int(label)) + 1 for label in labels]
            frames.append((frame_ids, boxes))
        instance, _ = instance_maps(grid, frames, len(ids) + 1)
        return {
            "instance": instance,
            "semantic": semantic_of_id[instance[0]],
            "valid": time_valid[present:],
            "pose": pose,
        }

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
