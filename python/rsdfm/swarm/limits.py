"""How large a sample of each stream a swarm process reads: a few times what the session sends, not the
wire format's 256 MiB, so that a receiver's memory is bounded by what its swarm needs.

Every limit is :data:`MARGIN` × the expected size of the stream's envelope, computed from the UAVs' network
(:class:`~rsdfm.session.agent.Network`, either backend: nothing here needs torch) and the session before
anything arrives:

- ``collab``: the session's message (the maps the network sends, :attr:`Network.message_shapes`, in the
  session's quantisation, uncompressed: zstd only makes it smaller, but for a few bytes of framing);
- ``local``: the lossless own-BEV message (f32 ``[C, Y, X]``);
- ``sensor``, ``link``, ``detections``: the largest thing a frame's record holds, the camera image or the
  dense maps of its detections (per mode: the heat map, and with the model's tasks the instance, semantic
  and future maps), as base64 in JSON, plus room for the numbers around them;
- ``status``: a heartbeat (:data:`rsdfm.swarm.network.STATUS_BYTES`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from rsdfm import codec
from rsdfm.session.agent import LOCAL_BEV, Network
from rsdfm.session.config import SessionConfig
from rsdfm.swarm.config import SwarmConfig
from rsdfm.swarm.network import COLLAB, DETECTIONS, LINK, LOCAL, SENSOR, STATUS, STATUS_BYTES

#: How many times its expected size a sample of a stream may be.
MARGIN = 4
#: Room for the envelope around a body (header, channel, signature).
ENVELOPE_BYTES = 512
#: Room for a record's JSON besides its arrays (poses, boxes, deliveries, refusals).
RECORD_SLACK_BYTES = 64 << 10
#: Modes a detections record holds (``no_collab``, ``rsdfm``).
MODES = 2


@dataclass(frozen=True)
class StreamLimits:
    """The largest envelope read, per stream."""

    message: int
    local: int
    record: int

    def by_stream(self) -> dict[str, int]:
        return {
            COLLAB: self.message,
            LOCAL: self.local,
            SENSOR: self.record,
            LINK: self.record,
            DETECTIONS: self.record,
            STATUS: STATUS_BYTES,
        }


def stream_limits(network: Network[Any], session: SessionConfig, swarm: SwarmConfig) -> StreamLimits:
    """The limits of a swarm playing ``session`` with ``network`` (whose camera images the UAVs record);
    ``swarm.max_message_bytes`` and ``max_record_bytes``, when set, win."""
    config = network.config.model
    channels = config.channels
    height, width = network.grid.shape
    header = codec.Header(
        sender=1,
        seq=0,
        stamp_ns=0,
        pose=(0.0, 0.0, 0.0),
        altitude=0.0,
        grid=network.grid.as_tuple(),
        window=network.window,
    )
    maps = {name: np.zeros(shape, np.float32) for name, shape in network.message_shapes.items()}
    message = codec.encode(maps, header, quant=session.quant)
    local = codec.encode(
        {LOCAL_BEV: np.zeros((channels, height, width), np.float32)}, header.replace(window=1)
    )
    tasks = config.tasks
    future = network.config.data.future_frames if "pred" in tasks else 0
    # Bytes per cell of a mode's dense maps: heat map f32; instances and semantics int64; future maps int64.
    per_cell = 4 + (16 if "seg" in tasks else 0) + (16 * (future + 1) if "pred" in tasks else 0)
    image_width, image_height = config.encoder.image_size
    largest = max(image_width * image_height * 3, MODES * per_cell * height * width)
    record = largest * 4 // 3 + RECORD_SLACK_BYTES  # base64
    return StreamLimits(
        message=swarm.max_message_bytes or MARGIN * (len(message) + ENVELOPE_BYTES),
        local=MARGIN * (len(local) + ENVELOPE_BYTES),
        record=swarm.max_record_bytes or MARGIN * (record + ENVELOPE_BYTES),
    )
