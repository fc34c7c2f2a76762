"""How a swarm runs, besides the session it plays (``rsdfm swarm`` flags; recorded in its MCAP metadata)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from pydantic import Field

from rsdfm.config_base import Section
from rsdfm.session.config import SessionConfig

#: The files a swarm writes into its output directory: the recording (``.partial`` until the session is
#: complete), detections and metrics (the recorder's), the report (the launcher's, at the end) and, while
#: it runs, where the processes listen.
RECORDING, DETECTIONS_JSON, METRICS_JSON, REPORT_JSON, RUNTIME_JSON = (
    "session.mcap",
    "detections.json",
    "metrics.json",
    "report.json",
    "swarm.json",
)


class SwarmConfig(Section):
    """The swarm's own settings; the frames, checkpoint, wire encoding and link model are the session's.

    Attributes:
        uavs: how many UAVs fly (cameras ``UAV_1`` … ``UAV_N`` of the dataset, wire ids 1 … N).
        realtime: pace frames at their keyframe stamps and fuse at capture + the link's deadline, in wall
            time; off: every frame as soon as the previous one is done, each receiver waiting for every
            live peer's message (at most ``peer_timeout_s``).
        replay_window_s: a message whose stamp is further than this from the receiver's clock is stale.
        peer_timeout_s: with ``realtime`` off, the longest a receiver waits for a live peer's message.
        startup_timeout_s: the longest every process waits for all the others to come up.
        max_message_bytes: the largest envelope a receiver reads; a larger one is refused unread.
        recorder_chunk_bytes: MCAP chunk size of the recording (a killed recorder loses at most one).
        close_timeout_s: the longest each Zenoh undeclare or close may take at shutdown.
        live_port: the recorder also serves every message it records to Foxglove, on 127.0.0.1 at this
            port (:class:`~rsdfm.deploy.live.LiveView`); None: no live view.
    """

    uavs: int = Field(5, ge=1)
    realtime: bool = False
    replay_window_s: float = Field(5.0, gt=0)
    peer_timeout_s: float = Field(60.0, gt=0)
    startup_timeout_s: float = Field(120.0, gt=0)
    max_message_bytes: int = Field(64 << 20, ge=1024)
    recorder_chunk_bytes: int = Field(1 << 20, ge=4096)
    close_timeout_s: float = Field(5.0, gt=0)
    live_port: int | None = Field(None, ge=0, le=65535)

    @property
    def uav_ids(self) -> tuple[int, ...]:
        """Wire ids 1 … N, matching the camera channels UAV_1 … UAV_N (as ``rsdfm.models.message.uav_ids``,
        which this light module does not import: the launcher stays free of torch)."""
        return tuple(range(1, self.uavs + 1))


@dataclass(frozen=True)
class UavSpec:
    """What a UAV process is told: who it is, what to play, where everybody listens, where its key is."""

    uav: int
    session: SessionConfig
    swarm: SwarmConfig
    ports: dict[int, int]  # UAV id → its listening port
    recorder_port: int
    keys: Path


@dataclass(frozen=True)
class RecorderSpec:
    """What the recorder process is told."""

    session: SessionConfig
    swarm: SwarmConfig
    port: int
    uav_ports: tuple[int, ...]
    keys: Path
    out: Path
