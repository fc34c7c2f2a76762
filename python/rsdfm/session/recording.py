"""One MCAP transcript per collaboration session (docs/design.md §7).

Channels:
- ``/uav/<id>/collab``: every message UAV ``id`` sent, as wire bytes (the codec picks the channel).
- ``/uav/<id>/local``: the UAV's own BEV ``[C, Y, X]`` as a lossless f32 wire message. It never crosses a
  link; it is recorded so that a replay can rebuild the receiver's fusion from the recording alone.
- ``/uav/<id>/link``: which peer messages reached UAV ``id`` for each frame (delivered / late / lost, and
  ``stale`` with its ``from_frame`` for an earlier frame's message fused in place of a late or lost one),
  which peers sent nothing by the deadline (``absent``) or were known to be down, and the messages it
  refused.
- Foxglove channels: ``/uav/<id>/camera`` (`foxglove.CompressedImage`), ``/tf`` (`foxglove.FrameTransform`),
  ``/uav/<id>/bev`` (`foxglove.Grid` of the fused heat map), ``/uav/<id>/detections`` and ``/gt``
  (`foxglove.SceneUpdate`); with the model's tasks ``/uav/<id>/instances`` (`foxglove.Grid` of the instance
  ids and their colours) and ``/uav/<id>/tracks`` (`foxglove.SceneUpdate` of the predicted future centre
  tracks as line strips).
- ``/session/frame``: the start of each frame (sequence number, dataset sample token).
- Metadata ``rsdfm.session``: the run config (JSON), the checkpoint path and its SHA-256.

With a live view (:class:`~rsdfm.deploy.live.LiveView`, ``--live``) every message recorded is also served
to Foxglove as it is written, on the same topic with the same schema and bytes; the file is the same.
"""

from __future__ import annotations

import io
import json
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from PIL import Image

from rsdfm import codec
from rsdfm.geometry import BevGrid
from rsdfm.session import foxglove
from rsdfm.session.link import Delivery, Rejection

if TYPE_CHECKING:
    from rsdfm.deploy.live import LiveView

SESSION_METADATA = "rsdfm.session"
LINK_SCHEMA_NAME = "rsdfm.LinkEvents"
LINK_SCHEMA: dict[str, Any] = {
    "title": LINK_SCHEMA_NAME,
    "type": "object",
    "properties": {
        "receiver": {"type": "integer"},
        "frame": {"type": "integer"},
        "deliveries": {
            "type": "array",
            "items": {
                "type": "object",
                "properties": {
                    "sender": {"type": "integer"},
                    "status": {"type": "string", "enum": ["delivered", "late", "lost", "stale"]},
                    "nbytes": {"type": "integer"},
                    "delay_s": {"type": "number"},
                    "from_frame": {"type": "integer"},
                },
                "required": ["sender", "status", "nbytes", "delay_s"],
            },
        },
        "absent": {"type": "array", "items": {"type": "integer"}},
        "down": {"type": "array", "items": {"type": "integer"}},
        "rejected": {
            "type": "array",
            "items": {
                "type": "object",
                "properties": {
                    "sender": {"type": ["integer", "null"]},
                    "reason": {"type": "string"},
                    "nbytes": {"type": "integer"},
                },
                "required": ["sender", "reason", "nbytes"],
            },
        },
    },
    "required": ["receiver", "frame", "deliveries"],
}
FRAME_TOPIC = "/session/frame"
FRAME_SCHEMA_NAME = "rsdfm.Frame"
FRAME_SCHEMA: dict[str, Any] = {
    "title": FRAME_SCHEMA_NAME,
    "type": "object",
    "properties": {"seq": {"type": "integer"}, "sample_token": {"type": "string"}},
    "required": ["seq", "sample_token"],
}
GT_COLOR = (0.1, 0.8, 0.2, 0.35)
PREDICTION_COLOR = (0.9, 0.2, 0.1, 0.6)
TRACK_THICKNESS_M = 0.3


def local_topic(uav_id: int) -> str:
    return f"/uav/{uav_id}/local"


def link_topic(uav_id: int) -> str:
    return f"/uav/{uav_id}/link"


class SessionRecorder:
    """Writes a session's transcript; a context manager that closes the file on exit."""

    def __init__(
        self,
        path: Path,
        config: dict[str, Any],
        checkpoint: Path,
        checkpoint_sha256: str,
        chunk_size: int = 1 << 20,
        live: LiveView | None = None,
    ) -> None:
        """``chunk_size``: uncompressed bytes per MCAP chunk; a writer killed mid-session loses at most
        the open chunk. ``live``: a view that serves every message too."""
        import torch  # here, not above: `rsdfm inspect` reads SESSION_METADATA without importing torch

        self._recorder = codec.Recorder(
            str(path),
            {
                "config": json.dumps(config, sort_keys=True),
                "checkpoint": str(checkpoint),
                "checkpoint_sha256": checkpoint_sha256,
                "format_version": str(codec.FORMAT_VERSION),
                # Float sums depend on how torch splits them over threads: a replay uses the same count.
                "torch_threads": str(torch.get_num_threads()),
            },
            name=SESSION_METADATA,
            chunk_size=chunk_size,
        )
        self._live = live

    def __enter__(self) -> SessionRecorder:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    def close(self) -> None:
        self._recorder.close()

    def add_metadata(self, name: str, values: dict[str, str]) -> None:
        """A further metadata record next to the session's (e.g. a swarm's roster)."""
        self._recorder.add_metadata(name, values)

    def _json(
        self, topic: str, schema_name: str, schema: str, message: dict[str, Any], stamp_ns: int
    ) -> None:
        payload = foxglove.encode(message)
        self._recorder.write_json(topic, schema_name, schema, payload, stamp_ns)
        if self._live is not None:
            self._live.json(topic, schema_name, schema, payload, stamp_ns)

    def _foxglove(self, topic: str, schema_name: str, message: dict[str, Any], stamp_ns: int) -> None:
        self._json(topic, schema_name, foxglove.schema_json(schema_name), message, stamp_ns)

    def frame(self, seq: int, sample_token: str, stamp_ns: int) -> None:
        """The start of frame ``seq``: which dataset sample it plays."""
        message = {"seq": seq, "sample_token": sample_token}
        self._json(FRAME_TOPIC, FRAME_SCHEMA_NAME, json.dumps(FRAME_SCHEMA), message, stamp_ns)

    def sent_message(self, data: bytes, stamp_ns: int) -> None:
        """A wire message as it left its sender (on its ``/uav/<id>/collab`` channel)."""
        self._recorder.write(data, stamp_ns)
        if self._live is not None:
            self._live.wire(codec.collab_topic(codec.decode_header(data).header.sender), data, stamp_ns)

    def local_bev(self, data: bytes, uav_id: int, stamp_ns: int) -> None:
        """The receiver-side state (own BEV) as a wire message, on the UAV's local channel."""
        self._recorder.write(data, stamp_ns, topic=local_topic(uav_id))
        if self._live is not None:
            self._live.wire(local_topic(uav_id), data, stamp_ns)

    def deliveries(
        self,
        receiver: int,
        frame: int,
        deliveries: Sequence[Delivery],
        stamp_ns: int,
        *,
        absent: Sequence[int] = (),
        down: Sequence[int] = (),
        rejected: Sequence[Rejection] = (),
    ) -> None:
        """What the link did with each peer message of ``frame`` addressed to ``receiver``; ``absent``:
        peers that sent nothing for the frame by its deadline, ``down``: peers known to be gone,
        ``rejected``: messages the receiver refused while it waited."""
        message = {
            "receiver": receiver,
            "frame": frame,
            "deliveries": [d.as_json() for d in deliveries],
            "absent": list(absent),
            "down": list(down),
            "rejected": [r.as_json() for r in rejected],
        }
        self._json(link_topic(receiver), LINK_SCHEMA_NAME, json.dumps(LINK_SCHEMA), message, stamp_ns)

    def camera(self, uav_id: int, image: np.ndarray, cam_to_world: np.ndarray, stamp_ns: int) -> None:
        """The UAV's camera image ``[H, W, 3]`` uint8 and the camera's pose in the world."""
        buffer = io.BytesIO()
        Image.fromarray(image).save(buffer, format="JPEG", quality=85)
        frame_id = f"{foxglove.uav_frame(uav_id)}/camera"
        image_message = foxglove.compressed_image(buffer.getvalue(), frame_id, stamp_ns)
        self._foxglove(f"/uav/{uav_id}/camera", "foxglove.CompressedImage", image_message, stamp_ns)
        transform = foxglove.camera_frame_transform(uav_id, cam_to_world, stamp_ns)
        self._foxglove("/tf", "foxglove.FrameTransform", transform, stamp_ns)

    def ground_frame(self, uav_id: int, ground_pose: Sequence[float], stamp_ns: int) -> None:
        """UAV ``uav_id``'s ground frame in the world."""
        transform = foxglove.ground_frame_transform(uav_id, ground_pose, stamp_ns)
        self._foxglove("/tf", "foxglove.FrameTransform", transform, stamp_ns)

    def bev_heatmap(self, uav_id: int, heat: np.ndarray, grid: BevGrid, stamp_ns: int) -> None:
        """A ``[Y, X]`` map in UAV ``uav_id``'s ground frame."""
        message = foxglove.bev_grid(heat, grid, foxglove.uav_frame(uav_id), stamp_ns)
        self._foxglove(f"/uav/{uav_id}/bev", "foxglove.Grid", message, stamp_ns)

    def boxes(
        self,
        topic: str,
        frame_id: str,
        boxes: np.ndarray,
        labels: Sequence[str],
        stamp_ns: int,
        *,
        ground_truth: bool,
    ) -> None:
        """Boxes ``[K, 9]`` in ``frame_id``; each update replaces the topic's previous boxes."""
        message = foxglove.box_scene(
            boxes,
            labels,
            frame_id,
            stamp_ns,
            GT_COLOR if ground_truth else PREDICTION_COLOR,
            "gt_" if ground_truth else "det_",
        )
        self._foxglove(topic, "foxglove.SceneUpdate", message, stamp_ns)

    def instances(self, uav_id: int, instance_map: np.ndarray, grid: BevGrid, stamp_ns: int) -> None:
        """A ``[Y, X]`` instance map (0 background) in UAV ``uav_id``'s ground frame."""
        message = foxglove.instance_grid(instance_map, grid, foxglove.uav_frame(uav_id), stamp_ns)
        self._foxglove(f"/uav/{uav_id}/instances", "foxglove.Grid", message, stamp_ns)

    def tracks(self, uav_id: int, track_ids: np.ndarray, tracks: np.ndarray, stamp_ns: int) -> None:
        """The centre tracks ``[I, T, 2]`` (x, y) metres of instances ``track_ids [I]`` in UAV ``uav_id``'s
        ground frame; each update replaces the topic's previous tracks."""
        frame_id = foxglove.uav_frame(uav_id)
        message = foxglove.track_scene(track_ids, tracks, frame_id, stamp_ns, TRACK_THICKNESS_M)
        self._foxglove(f"/uav/{uav_id}/tracks", "foxglove.SceneUpdate", message, stamp_ns)
