"""A UAV agent: its own model instance, its camera, and its end of the link.

Per frame an agent *senses* (encoder → GBG → HLFDC, then the crate encodes its message) and, once the
link has delivered what it could, *perceives* (crate decode → crate warp into its ground frame → fusion
→ heads → boxes). :func:`perceive` is a plain function of the ego's BEV and the peer messages, so a
replay rebuilds exactly what the live agent computed from the recording alone.
"""

from __future__ import annotations

import copy
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from rsdfm import codec
from rsdfm.models import RSDFM, exchange

# Name of the tensor that carries a UAV's own BEV on its local (never transmitted) channel.
LOCAL_BEV = "bev"


@dataclass(frozen=True)
class Perception:
    """What one ego concluded for one frame, in its ground frame.

    Attributes:
        boxes: ``[K, 9]`` (x, y, z, w, l, h, yaw, vx, vy); ``scores``: ``[K]``; ``labels``: ``[K]``.
        heatmap: ``[Y, X]`` max over classes of the detection heat map, in [0, 1].
        peers: the senders whose messages were fused.
    """

    boxes: np.ndarray
    scores: np.ndarray
    labels: np.ndarray
    heatmap: np.ndarray
    peers: tuple[int, ...]

    def as_json(self) -> dict[str, object]:
        return {
            "boxes": self.boxes.tolist(),
            "scores": self.scores.tolist(),
            "labels": self.labels.tolist(),
            "peers": list(self.peers),
        }


@torch.no_grad()
def perceive(
    model: RSDFM, bev_ego: Tensor, ego_pose: Sequence[float], peer_messages: Sequence[bytes]
) -> Perception:
    """Fuse the ego's ``F_bev [1, C, Y, X]`` with the decoded, warped peer messages and detect."""
    received = [exchange.receive(data, ego_pose) for data in peer_messages]
    outputs = model.heads(model.fuse(bev_ego, received))
    detection = model.decode_detections(outputs)[0]
    peers = tuple(codec.decode_header(data).header.sender for data in peer_messages)
    return Perception(
        boxes=detection["boxes"].double().numpy(),
        scores=detection["scores"].double().numpy(),
        labels=detection["labels"].numpy(),
        heatmap=outputs["heatmap"][0].sigmoid().amax(0).numpy(),
        peers=peers,
    )


class UavAgent:
    """One UAV with a private copy of the network."""

    def __init__(self, uav_id: int, model: RSDFM, quant: str = "f32", zstd_level: int = 0) -> None:
        self.uav_id = uav_id
        self.model = copy.deepcopy(model).eval()
        self.quant = quant
        self.zstd_level = zstd_level
        self._bev: Tensor | None = None
        self._pose: tuple[float, float, float] | None = None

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
        """Encode one camera frame ``[3, H, W]``: returns (message for the peers, local BEV message)."""
        bev = self.model.encode_view(image[None], intrinsics[None], cam_to_world[None], ground_pose[None])
        pose = tuple(float(v) for v in ground_pose.double())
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
        return message, local

    def perceive(self, peer_messages: Sequence[bytes]) -> Perception:
        """Fuse this frame's delivered peer messages (none: the ego alone) and detect."""
        if self._bev is None or self._pose is None:
            raise RuntimeError("perceive() before sense(): the agent has no BEV for this frame")
        return perceive(self.model, self._bev, self._pose, peer_messages)
