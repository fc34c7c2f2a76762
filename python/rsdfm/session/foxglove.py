"""Foxglove-viewable channels of a session recording (docs/design.md §7).

Messages are JSON with the field names of Foxglove's well-known schemas (`foxglove.Grid`,
`foxglove.SceneUpdate`, `foxglove.FrameTransform`, `foxglove.CompressedImage`), so Foxglove's 3D and
image panels show them without configuration. The JSON schemas below are our own minimal statements of
those messages (the fields we write, with their types); the schema *names* are what Foxglove keys on.

Instance maps are `foxglove.Grid` messages, not `foxglove.RawImage` ones: a grid lies in the UAV's ground
frame in the 3D panel, under its boxes and tracks, where an image would only show in a 2D panel. Each cell
carries its instance id (INT32) and that instance's colour as separate uint8 ``red``/``green``/``blue``/
``alpha`` fields (transparent background), the same colour as in the figures and the tracks.

Frames: ``world`` is the shared world frame; ``uav_<id>`` is UAV ``id``'s ground frame G_i
(docs/design.md §3); ``uav_<id>/camera`` is its OpenCV camera.
"""

from __future__ import annotations

import base64
import colorsys
import json
from collections.abc import Iterable, Sequence
from typing import Any

import numpy as np

from rsdfm.geometry import BevGrid, matrix_to_quaternion, yaw_to_quaternion

_NUMBER = {"type": "number"}
_STRING = {"type": "string"}
_INTEGER = {"type": "integer", "minimum": 0}
_TIME = {
    "type": "object",
    "properties": {"sec": _INTEGER, "nsec": {"type": "integer", "minimum": 0, "maximum": 999_999_999}},
    "required": ["sec", "nsec"],
}
_VECTOR3 = {
    "type": "object",
    "properties": {"x": _NUMBER, "y": _NUMBER, "z": _NUMBER},
    "required": ["x", "y", "z"],
}
_VECTOR2 = {"type": "object", "properties": {"x": _NUMBER, "y": _NUMBER}, "required": ["x", "y"]}
_QUATERNION = {
    "type": "object",
    "properties": {"x": _NUMBER, "y": _NUMBER, "z": _NUMBER, "w": _NUMBER},
    "required": ["x", "y", "z", "w"],
}
_POSE = {
    "type": "object",
    "properties": {"position": _VECTOR3, "orientation": _QUATERNION},
    "required": ["position", "orientation"],
}
_COLOR = {
    "type": "object",
    "properties": {"r": _NUMBER, "g": _NUMBER, "b": _NUMBER, "a": _NUMBER},
    "required": ["r", "g", "b", "a"],
}
_BASE64 = {"type": "string", "contentEncoding": "base64"}
_IDENTITY_POSE = {
    "position": {"x": 0.0, "y": 0.0, "z": 0.0},
    "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0},
}
DELETE_ALL = 1  # foxglove.SceneEntityDeletionType.ALL
LINE_STRIP = 0  # foxglove.LineType.LINE_STRIP
# foxglove.NumericType of the Grid fields we write.
UINT8, INT32, FLOAT32 = 1, 6, 7
# Golden-ratio hue steps: a colour is a function of the instance id alone (the same in every frame, panel
# and channel), and ids a few apart get far-apart hues.
HUE_STEP = (5**0.5 - 1) / 2
INSTANCE_SATURATION, INSTANCE_VALUE = 0.8, 0.9


def _message_schema(title: str, properties: dict[str, Any]) -> dict[str, Any]:
    return {"title": title, "type": "object", "properties": properties, "required": list(properties)}


SCHEMAS: dict[str, dict[str, Any]] = {
    "foxglove.Grid": _message_schema(
        "foxglove.Grid",
        {
            "timestamp": _TIME,
            "frame_id": _STRING,
            "pose": _POSE,
            "column_count": _INTEGER,
            "cell_size": _VECTOR2,
            "row_stride": _INTEGER,
            "cell_stride": _INTEGER,
            "fields": {
                "type": "array",
                "items": {
                    "type": "object",
                    "properties": {
                        "name": _STRING,
                        "offset": _INTEGER,
                        "type": {"type": "integer", "enum": [UINT8, INT32, FLOAT32]},
                    },
                    "required": ["name", "offset", "type"],
                },
            },
            "data": _BASE64,
        },
    ),
    "foxglove.SceneUpdate": _message_schema(
        "foxglove.SceneUpdate",
        {
            "deletions": {
                "type": "array",
                "items": {
                    "type": "object",
                    "properties": {
                        "timestamp": _TIME,
                        "type": {"type": "integer", "enum": [0, 1]},
                        "id": _STRING,
                    },
                    "required": ["timestamp", "type", "id"],
                },
            },
            "entities": {
                "type": "array",
                "items": {
                    "type": "object",
                    "properties": {
                        "timestamp": _TIME,
                        "frame_id": _STRING,
                        "id": _STRING,
                        "lifetime": {
                            "type": "object",
                            "properties": {"sec": {"type": "integer"}, "nsec": _INTEGER},
                            "required": ["sec", "nsec"],
                        },
                        "frame_locked": {"type": "boolean"},
                        "metadata": {
                            "type": "array",
                            "items": {
                                "type": "object",
                                "properties": {"key": _STRING, "value": _STRING},
                                "required": ["key", "value"],
                            },
                        },
                        "cubes": {
                            "type": "array",
                            "items": {
                                "type": "object",
                                "properties": {"pose": _POSE, "size": _VECTOR3, "color": _COLOR},
                                "required": ["pose", "size", "color"],
                            },
                        },
                        "lines": {
                            "type": "array",
                            "items": {
                                "type": "object",
                                "properties": {
                                    "type": {"type": "integer", "enum": [LINE_STRIP]},
                                    "pose": _POSE,
                                    "thickness": _NUMBER,
                                    "scale_invariant": {"type": "boolean"},
                                    "points": {"type": "array", "items": _VECTOR3},
                                    "color": _COLOR,
                                },
                                "required": [
                                    "type",
                                    "pose",
                                    "thickness",
                                    "scale_invariant",
                                    "points",
                                    "color",
                                ],
                            },
                        },
                    },
                    "required": ["timestamp", "frame_id", "id", "lifetime", "frame_locked"],
                },
            },
        },
    ),
    "foxglove.FrameTransform": _message_schema(
        "foxglove.FrameTransform",
        {
            "timestamp": _TIME,
            "parent_frame_id": _STRING,
            "child_frame_id": _STRING,
            "translation": _VECTOR3,
            "rotation": _QUATERNION,
        },
    ),
    "foxglove.CompressedImage": _message_schema(
        "foxglove.CompressedImage",
        {"timestamp": _TIME, "frame_id": _STRING, "data": _BASE64, "format": _STRING},
    ),
}


def schema_json(name: str) -> str:
    """The JSON text of a schema, as stored in the recording's schema record."""
    return json.dumps(SCHEMAS[name], separators=(",", ":"), sort_keys=True)


def encode(message: dict[str, Any]) -> bytes:
    """Compact UTF-8 JSON of one message."""
    return json.dumps(message, separators=(",", ":")).encode()


def uav_frame(uav_id: int) -> str:
    """Frame id of UAV ``uav_id``'s ground frame."""
    return f"uav_{uav_id}"


def _time(stamp_ns: int) -> dict[str, int]:
    return {"sec": stamp_ns // 1_000_000_000, "nsec": stamp_ns % 1_000_000_000}


def _quaternion(wxyz: np.ndarray) -> dict[str, float]:
    w, x, y, z = (float(v) for v in wxyz)
    return {"x": x, "y": y, "z": z, "w": w}


def ground_frame_transform(uav_id: int, ground_pose: Sequence[float], stamp_ns: int) -> dict[str, Any]:
    """`foxglove.FrameTransform` placing UAV ``uav_id``'s ground frame in the world."""
    x, y, yaw = (float(v) for v in ground_pose)
    return {
        "timestamp": _time(stamp_ns),
        "parent_frame_id": "world",
        "child_frame_id": uav_frame(uav_id),
        "translation": {"x": x, "y": y, "z": 0.0},
        "rotation": _quaternion(yaw_to_quaternion(yaw)),
    }


def camera_frame_transform(uav_id: int, cam_to_world: np.ndarray, stamp_ns: int) -> dict[str, Any]:
    """`foxglove.FrameTransform` placing UAV ``uav_id``'s camera (OpenCV axes) in the world."""
    t = cam_to_world[:3, 3]
    return {
        "timestamp": _time(stamp_ns),
        "parent_frame_id": "world",
        "child_frame_id": f"{uav_frame(uav_id)}/camera",
        "translation": {"x": float(t[0]), "y": float(t[1]), "z": float(t[2])},
        "rotation": _quaternion(matrix_to_quaternion(cam_to_world[:3, :3])),
    }


def bev_grid(values: np.ndarray, grid: BevGrid, frame_id: str, stamp_ns: int) -> dict[str, Any]:
    """`foxglove.Grid` of a ``[Y, X]`` float map in ``frame_id`` (one FLOAT32 field ``value``)."""
    cells = np.ascontiguousarray(values, dtype="<f4")
    return _grid_message(
        cells.tobytes(), cells.shape[1], 4, [("value", 0, FLOAT32)], grid, frame_id, stamp_ns
    )


def instance_colours(ids: np.ndarray) -> np.ndarray:
    """``[K]`` instance ids → ``[K, 3]`` RGB in [0, 1], the same for an id in every frame and view."""
    hues = (np.asarray(ids, dtype=np.float64) * HUE_STEP) % 1.0
    rgb = [colorsys.hsv_to_rgb(hue, INSTANCE_SATURATION, INSTANCE_VALUE) for hue in hues]
    return np.array(rgb, dtype=np.float64).reshape(-1, 3)


def instance_image(instance_map: np.ndarray) -> np.ndarray:
    """``[Y, X]`` instance ids → ``[Y, X, 4]`` uint8 RGBA: each instance in its colour, background clear."""
    ids, cells = np.unique(instance_map, return_inverse=True)
    palette = np.zeros((len(ids), 4), dtype=np.uint8)
    foreground = ids > 0
    palette[foreground, :3] = np.round(instance_colours(ids[foreground]) * 255)
    palette[foreground, 3] = 255
    return palette[cells.reshape(instance_map.shape)]


# One cell of an instance grid: the id (INT32) and its colour (RGBA, transparent background), so that
# Foxglove's 3D panel paints each instance in its figure colour ("RGBA (separate fields)" colour mode)
# while the id stays readable in the cell's tooltip.
INSTANCE_CELL = np.dtype(
    [("instance", "<i4"), ("red", "u1"), ("green", "u1"), ("blue", "u1"), ("alpha", "u1")]
)


def instance_grid(instance_map: np.ndarray, grid: BevGrid, frame_id: str, stamp_ns: int) -> dict[str, Any]:
    """`foxglove.Grid` of a ``[Y, X]`` instance map (0 background) in ``frame_id``: per cell its id and
    the instance's colour."""
    if instance_map.size and not 0 <= int(instance_map.min()) <= int(instance_map.max()) < 2**31:
        raise ValueError("instance ids are non-negative 32-bit integers")
    cells = np.empty(instance_map.shape, dtype=INSTANCE_CELL)
    cells["instance"] = instance_map
    rgba = instance_image(instance_map)
    for channel, name in enumerate(("red", "green", "blue", "alpha")):
        cells[name] = rgba[..., channel]
    layout: dict[str, Any] = dict(INSTANCE_CELL.fields or {})  # name → (dtype, byte offset), in order
    fields = [(name, layout[name][1], INT32 if name == "instance" else UINT8) for name in layout]
    return _grid_message(
        cells.tobytes(), instance_map.shape[1], INSTANCE_CELL.itemsize, fields, grid, frame_id, stamp_ns
    )


def _grid_message(
    data: bytes,
    cols: int,
    cell_stride: int,
    fields: Sequence[tuple[str, int, int]],
    grid: BevGrid,
    frame_id: str,
    stamp_ns: int,
) -> dict[str, Any]:
    """`foxglove.Grid` of row-major cells (``fields``: name, byte offset, NumericType) on ``grid`` in
    ``frame_id``; row 0 is y_min, as Foxglove's grid origin."""
    return {
        "timestamp": _time(stamp_ns),
        "frame_id": frame_id,
        "pose": {
            "position": {"x": grid.x_min, "y": grid.y_min, "z": 0.0},
            "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0},
        },
        "column_count": cols,
        "cell_size": {"x": grid.resolution, "y": grid.resolution},
        "row_stride": cols * cell_stride,
        "cell_stride": cell_stride,
        "fields": [{"name": name, "offset": offset, "type": kind} for name, offset, kind in fields],
        "data": base64.b64encode(data).decode(),
    }


def box_scene(
    boxes: Iterable[Sequence[float]],
    labels: Iterable[str],
    frame_id: str,
    stamp_ns: int,
    color: tuple[float, float, float, float],
    id_prefix: str,
) -> dict[str, Any]:
    """`foxglove.SceneUpdate` with one cube per box ``(x, y, z, w, l, h, yaw, ...)`` in ``frame_id``.

    The cube's x axis is the box heading, so its size is ``(l, w, h)``. The update first deletes every
    entity of the topic, so each frame's boxes replace the previous frame's (entities never expire).
    """
    r, g, b, a = color
    entities = []
    for index, (box, label) in enumerate(zip(boxes, labels, strict=True)):
        x, y, z, w, length, h, yaw = (float(v) for v in box[:7])
        entities.append(
            {
                "timestamp": _time(stamp_ns),
                "frame_id": frame_id,
                "id": f"{id_prefix}{index}",
                "lifetime": {"sec": 0, "nsec": 0},
                "frame_locked": False,
                "metadata": [{"key": "label", "value": label}],
                "cubes": [
                    {
                        "pose": {
                            "position": {"x": x, "y": y, "z": z},
                            "orientation": _quaternion(yaw_to_quaternion(yaw)),
                        },
                        "size": {"x": length, "y": w, "z": h},
                        "color": {"r": r, "g": g, "b": b, "a": a},
                    }
                ],
            }
        )
    deletions = [{"timestamp": _time(stamp_ns), "type": DELETE_ALL, "id": ""}]
    return {"deletions": deletions, "entities": entities}


def track_scene(
    track_ids: np.ndarray, tracks: np.ndarray, frame_id: str, stamp_ns: int, thickness: float
) -> dict[str, Any]:
    """`foxglove.SceneUpdate` with one entity per instance ``track_ids[k]``: a line strip at z = 0 through
    the (x, y) points of ``tracks [I, T, 2]`` in ``frame_id`` where they are finite (NaN: the instance
    has no cell at that keyframe), in the instance's colour. The update replaces the topic's last one."""
    entities = []
    for instance, track, (r, g, b) in zip(track_ids, tracks, instance_colours(track_ids), strict=True):
        points = [{"x": float(x), "y": float(y), "z": 0.0} for x, y in track[np.isfinite(track).all(1)]]
        entities.append(
            {
                "timestamp": _time(stamp_ns),
                "frame_id": frame_id,
                "id": f"track_{int(instance)}",
                "lifetime": {"sec": 0, "nsec": 0},
                "frame_locked": False,
                "metadata": [{"key": "instance", "value": str(int(instance))}],
                "lines": [
                    {
                        "type": LINE_STRIP,
                        "pose": _IDENTITY_POSE,
                        "thickness": thickness,
                        "scale_invariant": False,
                        "points": points,
                        "color": {"r": float(r), "g": float(g), "b": float(b), "a": 1.0},
                    }
                ],
            }
        )
    deletions = [{"timestamp": _time(stamp_ns), "type": DELETE_ALL, "id": ""}]
    return {"deletions": deletions, "entities": entities}


def compressed_image(jpeg: bytes, frame_id: str, stamp_ns: int) -> dict[str, Any]:
    """`foxglove.CompressedImage` of JPEG bytes."""
    return {
        "timestamp": _time(stamp_ns),
        "frame_id": frame_id,
        "data": base64.b64encode(jpeg).decode(),
        "format": "jpeg",
    }
