"""A UAV agent: its own model instance, its camera, and its end of the link.

Per frame an agent *senses* (encoder → GBG → HLFDC, then the crate encodes its message) and, once the
link has delivered what it could, *perceives* (crate decode → crate warp into its ground frame → fusion
→ heads → the model's post-processor: boxes, and with the model's tasks instances and their future).
:func:`fuse_and_decode` is a plain function of the ego's BEV, the peer messages and the ego's
:class:`FusedHistory`, so a replay rebuilds exactly what the live agent computed from the recording alone.

The steps that are not a module of the network run as named stages (``gbg_index``, ``encode``,
``decode``, ``warp``, ``fuse``, ``det_decode``, ``seg_decode``, ``pred_decode``) of the agent's
:data:`~rsdfm.models.postprocess.Stage`: `rsdfm bench session` gives it a clock; by default nothing is
timed.
"""

from __future__ import annotations

import copy
import dataclasses
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor

from rsdfm import codec
from rsdfm.data.sample import Sample
from rsdfm.models import RSDFM
from rsdfm.models.heads.prediction import temporal_input
from rsdfm.models.message import bev_header, receive_decoded
from rsdfm.models.postprocess import DecodedOutputs, Stage, untimed

# Name of the tensor that carries a UAV's own BEV on its local (never transmitted) channel.
LOCAL_BEV = "bev"

Pose = tuple[float, float, float]


@dataclass(frozen=True)
class AgentPerception(DecodedOutputs):
    """What one ego concluded for one frame: its decoded outputs (in its ground frame, see
    :class:`~rsdfm.models.postprocess.DecodedOutputs`) and ``peers``, the senders whose messages it
    fused."""

    peers: tuple[int, ...] = ()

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


@torch.no_grad()
def fuse_and_decode(
    model: RSDFM,
    bev_ego: Tensor,
    ego_pose: Sequence[float],
    peer_messages: Sequence[bytes],
    history: FusedHistory | None = None,
    stage: Stage = untimed,
) -> AgentPerception:
    """Fuse the ego's ``F_bev [1, C, Y, X]`` with the decoded, warped peer messages, run the heads and
    decode their outputs (boxes, and with the model's tasks instances and their future).

    ``history`` holds the ego's fused BEVs of its earlier keyframes in this mode; this keyframe's is set
    as its present one. Without it, the prediction sees this keyframe alone (repeated). ``stage`` names
    the steps for a caller that times them.
    """
    with stage("decode"):
        messages = [codec.decode(data) for data in peer_messages]
    with stage("warp"):
        received = [receive_decoded(message, ego_pose) for message in messages]
    with stage("fuse"):
        fused = model.fuse(bev_ego, received)
    outputs = model.heads(fused)
    pose: Pose = (float(ego_pose[0]), float(ego_pose[1]), float(ego_pose[2]))
    if model.prediction_head is not None:
        window = (history if history is not None else FusedHistory(0)).window(fused, pose)
        with stage("warp"):
            frames = temporal_input(window, model.past_frames, model.grid)
        outputs |= model.predict(frames)
    (decoded,) = model.decode(outputs, stage)
    fields = {item.name: getattr(decoded, item.name) for item in dataclasses.fields(decoded)}
    return AgentPerception(**fields, peers=tuple(message.header.sender for message in messages))


class UavAgent:
    """One UAV with a private copy of the network and, per mode, its own :class:`FusedHistory`; ``stage``
    names its steps for a caller that times them (see the module docstring)."""

    def __init__(
        self, uav_id: int, model: RSDFM, quant: str = "f32", zstd_level: int = 0, stage: Stage = untimed
    ) -> None:
        self.uav_id = uav_id
        self.model = copy.deepcopy(model).eval()
        self.quant = quant
        self.zstd_level = zstd_level
        self.stage = stage
        self._bev: Tensor | None = None
        self._pose: Pose | None = None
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
        model, stage = self.model, self.stage
        views = intrinsics[None], cam_to_world[None], ground_pose[None]
        features = model.encoder(image[None])
        with stage("gbg_index"):  # built on its own (GBG caches it for the pooling), so that its share shows
            model.gbg.pooling_index_for(*views, tuple(features.shape[-2:]))
        bev = model.gbg(features, *views)  # = model.encode_view
        x, y, yaw = (float(v) for v in ground_pose.double())
        pose: Pose = (x, y, yaw)
        header = bev_header(
            self.uav_id,
            seq=seq,
            stamp_ns=stamp_ns,
            pose=pose,
            altitude=altitude,
            grid=model.grid,
            window=model.window,
        )
        compressed = {name: maps[0].numpy() for name, maps in model.compress(bev).items()}
        with stage("encode"):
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

    def perceive(self, peer_messages: Sequence[bytes], mode: str = "rsdfm") -> AgentPerception:
        """Fuse this frame's delivered peer messages (none: the ego alone), detect, and with the model's
        tasks segment and predict from ``mode``'s history (``no_collab``: the ego's fusions of itself
        alone; ``rsdfm``: its collaborative ones): :func:`fuse_and_decode`."""
        if self._bev is None or self._pose is None:
            raise RuntimeError("perceive() before sense(): the agent has no BEV for this frame")
        history = self._histories.setdefault(mode, FusedHistory(self.model.past_frames))
        return fuse_and_decode(self.model, self._bev, self._pose, peer_messages, history, self.stage)
