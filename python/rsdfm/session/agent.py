"""A UAV agent: its own model instance, its camera, and its end of the link.

Per frame an agent *senses* (encoder → GBG → HLFDC, then the crate encodes its message) and, once the
link has delivered what it could, *perceives* (crate decode → crate warp into its ground frame → fusion
→ heads → boxes, and with the model's tasks instances and their future). :func:`perceive` is a plain
function of the ego's BEV, the peer messages and the ego's :class:`FusedHistory`, so a replay rebuilds
exactly what the live agent computed from the recording alone.
"""

from __future__ import annotations

import copy
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from rsdfm import codec
from rsdfm.config import WireQuant
from rsdfm.data.sample import Sample
from rsdfm.geometry import BevGrid
from rsdfm.models import RSDFM, exchange
from rsdfm.models.heads.prediction import instance_tracks, temporal_input

# Name of the tensor that carries a UAV's own BEV on its local (never transmitted) channel.
LOCAL_BEV = "bev"

Pose = tuple[float, float, float]


@dataclass(frozen=True)
class Perception:
    """What one ego concluded for one frame, in its ground frame (row ↔ y, column ↔ x of its grid).

    Attributes:
        boxes: ``[K, 9]`` (x, y, z, w, l, h, yaw, vx, vy); ``scores``: ``[K]``; ``labels``: ``[K]``.
        heatmap: ``[Y, X]`` max over classes of the detection heat map, in [0, 1].
        peers: the senders whose messages were fused.
        instances: with ``seg``, ``[Y, X]`` int64 instance ids of the present keyframe (0 background,
            1..I), else None.
        semantic: with ``seg``, ``[Y, X]`` int64 classes of the segmentation head's argmax (0 background),
            else None.
        future_instances: with ``pred``, ``[F + 1, Y, X]`` int64 ids of the present (index 0, equal to
            ``instances``) and the F future keyframes, all in the present ground frame, else None.
        future_foreground: with ``pred``, ``[F + 1, Y, X]`` int64, 1 on the predicted foreground: the
            segmentation head's at the present, the prediction head's at the future keyframes, else None.
        track_ids: with ``pred``, ``[I]`` the ids of ``future_instances`` (ascending), else None.
        tracks: with ``pred``, ``[I, F + 1, 2]`` float64 (x, y) in metres in the present ground frame:
            the centre (mean cell) of instance ``track_ids[k]`` at each keyframe, NaN where it has no
            cell, else None.
    """

    boxes: np.ndarray
    scores: np.ndarray
    labels: np.ndarray
    heatmap: np.ndarray
    peers: tuple[int, ...]
    instances: np.ndarray | None = None
    semantic: np.ndarray | None = None
    future_instances: np.ndarray | None = None
    future_foreground: np.ndarray | None = None
    track_ids: np.ndarray | None = None
    tracks: np.ndarray | None = None

    def as_json(self) -> dict[str, object]:
        return {
            "boxes": self.boxes.tolist(),
            "scores": self.scores.tolist(),
            "labels": self.labels.tolist(),
            "peers": list(self.peers),
        }


class FusedHistory:
    """One ego's own fused BEVs in one mode, for its prediction head: those of its last ``past_frames``
    keyframes (a ring, oldest first, each ``[1, C, Y, X]`` in the ego's ground frame at its keyframe with
    that ground pose) and the present keyframe's.

    :meth:`window` sets the present keyframe's map (again, if called twice in a keyframe) and returns the
    whole window; :meth:`advance` moves on to the next keyframe, the present one joining the ring. Early in
    a scene the window is short and :func:`~rsdfm.models.heads.prediction.temporal_input` repeats its
    oldest map, as the dataset repeats the oldest available keyframe.
    """

    def __init__(self, past_frames: int) -> None:
        self._past: deque[tuple[Tensor, Pose]] = deque(maxlen=past_frames)
        self._present: tuple[Tensor, Pose] | None = None

    def window(self, fused: Tensor, pose: Pose) -> list[tuple[Tensor, Pose]]:
        """The ring and then ``(fused, pose)``, the present keyframe's, oldest first."""
        self._present = (fused, pose)
        return [*self._past, self._present]

    def advance(self) -> None:
        """The present keyframe becomes the newest past one (the oldest leaves a full ring)."""
        if self._present is not None:
            self._past.append(self._present)
            self._present = None


def metric_tracks(centres: Tensor, grid: BevGrid) -> np.ndarray:
    """``[I, T, 2]`` centre cells (col, row) → ``[I, T, 2]`` float64 (x, y) in metres on ``grid``."""
    cells = centres.double().numpy()
    origin = np.array([grid.x_min, grid.y_min])
    return origin + (cells + 0.5) * grid.resolution


@torch.no_grad()
def perceive(
    model: RSDFM,
    bev_ego: Tensor,
    ego_pose: Sequence[float],
    peer_messages: Sequence[bytes],
    history: FusedHistory | None = None,
) -> Perception:
    """Fuse the ego's ``F_bev [1, C, Y, X]`` with the decoded, warped peer messages, detect, and with the
    model's tasks segment and predict.

    ``history`` holds the ego's fused BEVs of its earlier keyframes in this mode; this keyframe's is set
    as its present one. Without it, the prediction sees this keyframe alone (repeated).
    """
    received = [exchange.receive(data, ego_pose) for data in peer_messages]
    fused = model.fuse(bev_ego, received)
    outputs = model.heads(fused)
    pose: Pose = (float(ego_pose[0]), float(ego_pose[1]), float(ego_pose[2]))
    if model.prediction_head is not None:
        window = (history if history is not None else FusedHistory(0)).window(fused, pose)
        outputs |= model.predict(temporal_input(window, model.past_frames, model.grid))
    detection = model.decode_detections(outputs)[0]
    peers = tuple(codec.decode_header(data).header.sender for data in peer_messages)
    found: dict[str, np.ndarray] = {}
    if model.instance_head is not None:
        instances = model.decode_instances(outputs)
        semantic = outputs["seg.segmentation"][0].argmax(0)
        found |= {"instances": instances[0].ids.numpy(), "semantic": semantic.numpy()}
        if model.prediction_head is not None:
            future = model.decode_future(outputs, instances)[0]
            ids, centres = instance_tracks(future)
            foreground = outputs["pred.segmentation"][0].argmax(1) > 0
            foreground[0] = semantic > 0
            found |= {
                "future_instances": future.numpy(),
                "future_foreground": foreground.long().numpy(),
                "track_ids": ids.numpy(),
                "tracks": metric_tracks(centres, model.grid),
            }
    return Perception(
        boxes=detection["boxes"].double().numpy(),
        scores=detection["scores"].double().numpy(),
        labels=detection["labels"].numpy(),
        heatmap=outputs["heatmap"][0].sigmoid().amax(0).numpy(),
        peers=peers,
        **found,
    )


class UavAgent:
    """One UAV with a private copy of the network and, per mode, its own :class:`FusedHistory`."""

    def __init__(self, uav_id: int, model: RSDFM, quant: WireQuant = "f32", zstd_level: int = 0) -> None:
        self.uav_id = uav_id
        self.model = copy.deepcopy(model).eval()
        self.quant = quant
        self.zstd_level = zstd_level
        self._bev: Tensor | None = None
        self._pose: tuple[float, float, float] | None = None
        self._histories: dict[str, FusedHistory] = {}

    @torch.no_grad()
    def sense(
        self,
        image: Tensor,
        intrinsics: Tensor,
        cam_to_world: Tensor,
        ground_pose: Tensor,
        altitude: float,
        *,
        seq: int,
        stamp_ns: int,
    ) -> tuple[bytes, bytes]:
        """Encode one camera frame ``[3, H, W]`` (the next keyframe): returns (message for the peers,
        local BEV message)."""
        bev = self.model.encode_view(image[None], intrinsics[None], cam_to_world[None], ground_pose[None])
        x, y, yaw = (float(v) for v in ground_pose.double())
        pose = (x, y, yaw)
        header = codec.Header(
            sender=self.uav_id,
            seq=seq,
            stamp_ns=stamp_ns,
            pose=pose,
            altitude=altitude,
            grid=self.model.grid.as_tuple(),
            window=self.model.window,
        )
        compressed = {name: maps[0].numpy() for name, maps in self.model.compress(bev).items()}
        message = codec.encode(compressed, header, quant=self.quant, zstd_level=self.zstd_level)
        # The local BEV is lossless (f32, window 1): replay must see exactly what the agent fused.
        local = codec.encode({LOCAL_BEV: bev[0].numpy()}, header.replace(window=1))
        self._bev, self._pose = bev, pose
        for history in self._histories.values():
            history.advance()
        return message, local

    def sense_sample(self, sample: Sample, view: int, *, seq: int, stamp_ns: int) -> tuple[bytes, bytes]:
        """:meth:`sense` of camera ``view`` of a dataset sample (one keyframe seen by every UAV)."""
        return self.sense(
            sample.images[view],
            sample.intrinsics[view],
            sample.cam_to_world[view],
            sample.ground_pose[view],
            float(sample.altitude[view]),
            seq=seq,
            stamp_ns=stamp_ns,
        )

    def perceive(self, peer_messages: Sequence[bytes], mode: str = "rsdfm") -> Perception:
        """Fuse this frame's delivered peer messages (none: the ego alone), detect, and with the model's
        tasks segment and predict from ``mode``'s history (``no_collab``: the ego's fusions of itself
        alone; ``rsdfm``: its collaborative ones)."""
        if self._bev is None or self._pose is None:
            raise RuntimeError("perceive() before sense(): the agent has no BEV for this frame")
        history = self._histories.setdefault(mode, FusedHistory(self.model.past_frames))
        return perceive(self.model, self._bev, self._pose, peer_messages, history)
