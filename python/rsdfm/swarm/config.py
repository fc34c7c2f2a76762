"""How a swarm runs, besides the session it plays (``rsdfm swarm`` flags; recorded in its MCAP metadata)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from pydantic import Field

from rsdfm.config_base import Section
from rsdfm.errors import RsdfmError
from rsdfm.session.config import SessionConfig


class SwarmError(RsdfmError):
    """A swarm could not start, a process of it failed, or its session did not complete."""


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
        transport: ``tcp``, or ``tls``: mutual TLS between the processes, each with a certificate of the
            swarm's CA (``rsdfm keygen``), so that a peer without one cannot connect at all.
        replay_window_s: a message whose stamp is further than this from the receiver's clock is stale.
        peer_timeout_s: with ``realtime`` off, the longest a receiver waits for a live peer's message.
        peer_down_s: a member of which nothing signed has arrived for this long is down (not waited for)
            until it is heard again.
        startup_timeout_s: the longest the swarm may take to assemble (every member hearing every other)
            once every process is up: what each takes to import and load its model is not counted.
        max_message_bytes: the largest collaboration message a receiver reads (None: 4× the size of the
            session's message); a larger one is refused unread.
        max_record_bytes: the largest record (sensor, link, detections) the recorder reads (None: 4× what
            the session's largest record holds: its camera image, or its detections' dense maps).
        inbox_capacity: the most samples a receiver holds per sender before it drops (and counts) more.
        recorder_chunk_bytes: MCAP chunk size of the recording (a killed recorder loses at most one).
        close_timeout_s: the longest each Zenoh undeclare or close may take at shutdown.
        live_port: the recorder also serves every message it records to Foxglove, on 127.0.0.1 at this
            port (:class:`~rsdfm.deploy.live.LiveView`); None: no live view.
    """

    uavs: int = Field(5, ge=1)
    realtime: bool = False
    transport: Literal["tcp", "tls"] = "tcp"
    replay_window_s: float = Field(5.0, gt=0)
    peer_timeout_s: float = Field(60.0, gt=0)
    peer_down_s: float = Field(3.0, gt=0)
    startup_timeout_s: float = Field(120.0, gt=0)
    max_message_bytes: int | None = Field(None, ge=1024)
    max_record_bytes: int | None = Field(None, ge=1024)
    inbox_capacity: int = Field(64, ge=1)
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
    """What a UAV process is told: who it is, what to play, where everybody listens, where its key is,
    the public key of the recorder's heartbeats and the run id (both made for this run)."""

    uav: int
    session: SessionConfig
    swarm: SwarmConfig
    ports: dict[int, int]  # UAV id → its listening port
    recorder_port: int
    keys: Path
    recorder_key: bytes
    run: bytes  # the run id every envelope of this run is signed for


@dataclass(frozen=True)
class RecorderSpec:
    """What the recorder process is told; ``key`` is its private key, made for this run."""

    session: SessionConfig
    swarm: SwarmConfig
    port: int
    uav_ports: tuple[int, ...]
    keys: Path
    key: Path
    run: bytes
    out: Path
