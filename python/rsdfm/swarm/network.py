"""Zenoh for the swarm: loopback-only peer sessions, the key space, callbacks that only enqueue.

Key space (the channel ``uav/<id>/<stream>`` of an envelope is the key ``rsdfm/uav/<id>/<stream>``):

- ``rsdfm/uav/<id>/collab``: the UAV's collaboration message (peers fuse it; the recorder records it);
- ``rsdfm/uav/<id>/local``: its own BEV as a lossless message, for the recorder only (what a replay needs);
- ``rsdfm/uav/<id>/sensor``: a record of its frame: camera image, poses, the dataset's ground truth;
- ``rsdfm/uav/<id>/link``: a record of what reached it for the frame and what it refused;
- ``rsdfm/uav/<id>/detections``: a record of its detections (with and without collaboration);
- ``rsdfm/uav/<id>/status`` and ``rsdfm/recorder/status``: each process's signed heartbeats
  (:mod:`rsdfm.swarm.membership`); the recorder signs as member :data:`RECORDER`;
- liveliness tokens ``rsdfm/uav/<id>/alive``.

Zenoh callbacks run on Zenoh's threads: they copy the bytes into :attr:`Node.inbox` and return. Decoding,
verification and fusion happen on the process's own thread, which drains the inbox.
"""

from __future__ import annotations

import json
import logging
import queue
import socket
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from types import TracebackType
from typing import Any

import zenoh

log = logging.getLogger(__name__)

PREFIX = "rsdfm"
LOOPBACK = "127.0.0.1"
COLLAB, LOCAL, SENSOR, LINK, DETECTIONS, STATUS = "collab", "local", "sensor", "link", "detections", "status"
#: The recorder's member id on the network (UAV ids start at 1).
RECORDER = 0


def channel_of(member: int, stream: str) -> str:
    """The channel of one of a member's streams: ``uav/3/collab``, or ``recorder/status`` for the recorder."""
    return f"recorder/{stream}" if member == RECORDER else f"uav/{member}/{stream}"


def key_of(channel: str) -> str:
    """The Zenoh key of an envelope channel: ``uav/3/collab`` → ``rsdfm/uav/3/collab``."""
    return f"{PREFIX}/{channel}"


def alive_key(uav: int) -> str:
    return f"{PREFIX}/uav/{uav}/alive"


@dataclass(frozen=True)
class StreamKey:
    """What a key ``rsdfm/uav/<id>/<stream>`` or ``rsdfm/recorder/<stream>`` names; ``sender`` is None
    when ``<id>`` is no number."""

    channel: str
    sender: int | None
    stream: str


def parse_key(key: str) -> StreamKey | None:
    """The parts of a member's key, or None for any other key."""
    parts = key.split("/")
    if len(parts) == 3 and parts[:2] == [PREFIX, "recorder"]:
        return StreamKey("/".join(parts[1:]), RECORDER, parts[2])
    if len(parts) != 4 or parts[0] != PREFIX or parts[1] != "uav":
        return None
    sender = int(parts[2]) if parts[2].isdecimal() else None
    return StreamKey("/".join(parts[1:]), sender, parts[3])


def free_ports(count: int) -> list[int]:
    """``count`` distinct TCP ports that are free on the loopback now (the OS picks them)."""
    sockets = [socket.socket(socket.AF_INET, socket.SOCK_STREAM) for _ in range(count)]
    try:
        for sock in sockets:
            sock.bind((LOOPBACK, 0))
        return [sock.getsockname()[1] for sock in sockets]
    finally:
        for sock in sockets:
            sock.close()


def endpoint(port: int) -> str:
    return f"tcp/{LOOPBACK}:{port}"


def loopback_config(listen_port: int | None, connect_ports: Sequence[int]) -> zenoh.Config:
    """A peer-mode session that listens on ``127.0.0.1:listen_port`` only (None: listens nowhere) and
    connects to the given loopback ports; no multicast scouting and no gossip, so it neither announces
    itself nor learns of anybody it was not told about."""
    config = zenoh.Config()
    config.insert_json5("mode", json.dumps("peer"))
    config.insert_json5(
        "listen/endpoints", json.dumps([] if listen_port is None else [endpoint(listen_port)])
    )
    config.insert_json5("connect/endpoints", json.dumps([endpoint(port) for port in connect_ports]))
    # The processes start at different times: retry often, so the swarm assembles as soon as all listen.
    retry = {"period_init_ms": 100, "period_max_ms": 500, "period_increase_factor": 2}
    config.insert_json5("connect/retry", json.dumps(retry))
    config.insert_json5("scouting/multicast/enabled", "false")
    config.insert_json5("scouting/gossip/enabled", "false")
    # Nothing to scout for: open at once instead of waiting the default half second for answers.
    config.insert_json5("scouting/delay", "0")
    return config


@dataclass(frozen=True)
class Arrival:
    """A sample as a callback saw it: its key, payload and attachment bytes."""

    key: str
    payload: bytes
    attachment: bytes | None


@dataclass(frozen=True)
class Presence:
    """A liveliness change: the token ``key`` appeared (``alive``) or went away."""

    key: str
    alive: bool


def bounded(action: Callable[[], object], timeout_s: float, what: str) -> bool:
    """Run ``action`` on a helper thread and wait at most ``timeout_s``; False (and a warning) if it
    failed or did not finish in time (the daemon thread is then left behind; the process exits anyway)."""
    finished = threading.Event()
    failure: list[BaseException] = []

    def run() -> None:
        try:
            action()
        except Exception as exc:  # a close that fails must not stop the others from running
            failure.append(exc)
        finally:
            finished.set()

    threading.Thread(target=run, name=f"rsdfm {what}", daemon=True).start()
    if not finished.wait(timeout_s):
        log.warning("%s did not finish within %.1f s", what, timeout_s)
        return False
    if failure:
        log.warning("%s failed: %s", what, failure[0])
        return False
    return True


class Node:
    """One process's Zenoh session and everything it declared; a context manager.

    ``close`` (also on ``__exit__``) undeclares every token and subscriber, then closes the session, each
    step bounded by ``close_timeout_s``.
    """

    def __init__(self, config: zenoh.Config, close_timeout_s: float) -> None:
        self.inbox: queue.Queue[Arrival | Presence] = queue.Queue()
        self._close_timeout_s = close_timeout_s
        self._declared: list[Any] = []
        self._session = zenoh.open(config)

    def __enter__(self) -> Node:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()

    def subscribe(self, key_expr: str) -> None:
        """Enqueue every sample another process puts on ``key_expr`` (our own are not delivered)."""

        def enqueue(sample: zenoh.Sample) -> None:
            attachment = None if sample.attachment is None else sample.attachment.to_bytes()
            self.inbox.put(Arrival(str(sample.key_expr), sample.payload.to_bytes(), attachment))

        self._declared.append(
            self._session.declare_subscriber(key_expr, enqueue, allowed_origin=zenoh.Locality.REMOTE)
        )

    def watch(self, key_expr: str) -> None:
        """Enqueue every appearance and disappearance of a liveliness token on ``key_expr``, those that
        exist already included."""

        def enqueue(sample: zenoh.Sample) -> None:
            self.inbox.put(Presence(str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT))

        self._declared.append(self._session.liveliness().declare_subscriber(key_expr, enqueue, history=True))

    def announce(self, key: str) -> None:
        """Declare a liveliness token: ``key`` is up while this session is."""
        self._declared.append(self._session.liveliness().declare_token(key))

    def put(self, key: str, payload: bytes, attachment: bytes | None = None) -> None:
        """Publish reliably: a full queue blocks the sender rather than dropping the sample."""
        self._session.put(
            key, payload, attachment=attachment, congestion_control=zenoh.CongestionControl.BLOCK
        )

    def close(self) -> None:
        # Tokens and subscribers first (latest first), then the session: each bounded.
        while self._declared:
            entity = self._declared.pop()
            bounded(entity.undeclare, self._close_timeout_s, f"undeclaring {type(entity).__name__}")
        if not self._session.is_closed():
            bounded(self._session.close, self._close_timeout_s, "closing the Zenoh session")
