"""Links between UAVs: what arrives, when, and what is lost.

A link carries encoded messages (bytes from `rsdfm.codec.encode`) from one sender to every peer. The
in-process implementation models, per directed link, a bandwidth budget, a fixed latency and random
loss. A message that does not arrive before the receiver's fusion deadline is absent for that frame:
the receiver fuses what it has (late messages are not used for later frames either, since they describe
a scene that has moved on).
"""

from __future__ import annotations

import random
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Protocol

from pydantic import Field

from rsdfm.config_base import Section


class DeliveryStatus(StrEnum):
    """Fate of one message on one directed link."""

    DELIVERED = "delivered"
    LATE = "late"
    LOST = "lost"


class LinkConfig(Section):
    """Per-link channel model (the session config's ``link`` section).

    Attributes:
        bandwidth_bytes_per_s: link throughput; ``None`` for an unlimited link.
        latency_s: fixed one-way delay added to every message.
        loss_probability: chance that a message is lost outright, independently per directed link.
        deadline_s: time after capture at which a receiver fuses whatever has arrived.
        seed: seed of the loss process, so that a session is reproducible.
    """

    bandwidth_bytes_per_s: float | None = Field(None, gt=0)
    latency_s: float = Field(0.0, ge=0)
    loss_probability: float = Field(0.0, ge=0, le=1)
    deadline_s: float = Field(0.5, ge=0)
    seed: int = 0

    def arrival_delay_s(self, nbytes: int) -> float:
        """Seconds from send to complete arrival of an ``nbytes`` message."""
        transfer = 0.0 if self.bandwidth_bytes_per_s is None else nbytes / self.bandwidth_bytes_per_s
        return self.latency_s + transfer

    def fate(self, nbytes: int, lost: bool) -> tuple[DeliveryStatus, float]:
        """What happens to an ``nbytes`` message on one directed link, given the loss draw ``lost``:
        ``(status, arrival delay in s)``."""
        delay = self.arrival_delay_s(nbytes)
        if lost:
            return DeliveryStatus.LOST, delay
        if delay > self.deadline_s:
            return DeliveryStatus.LATE, delay
        return DeliveryStatus.DELIVERED, delay


@dataclass(frozen=True)
class Delivery:
    """One message as seen by one receiver."""

    sender: int
    receiver: int
    frame: int
    nbytes: int
    status: DeliveryStatus
    delay_s: float
    data: bytes | None  # None unless delivered

    def as_json(self) -> dict[str, object]:
        """What a recording keeps of it (the bytes are recorded on the sender's channel)."""
        return {
            "sender": self.sender,
            "status": self.status.value,
            "nbytes": self.nbytes,
            "delay_s": self.delay_s,
        }


@dataclass(frozen=True)
class Rejection:
    """A message a receiver refused before fusing anything of it (a bad signature, a replay, garbage).

    Attributes:
        sender: the sender it arrived as (named by the channel it came on); None if the channel names none.
        reason: an ``rsdfm.codec.AuthenticationError`` reason, or the snake_case kind of the codec error.
        nbytes: its size.
    """

    sender: int | None
    reason: str
    nbytes: int

    def as_json(self) -> dict[str, object]:
        return {"sender": self.sender, "reason": self.reason, "nbytes": self.nbytes}


class Link(Protocol):
    """What a UAV agent needs from the network."""

    def publish(self, sender: int, frame: int, data: bytes) -> None:
        """Send ``data`` from ``sender`` to every peer for ``frame``."""
        ...

    def collect(self, receiver: int, frame: int) -> list[Delivery]:
        """Every peer message of ``frame`` addressed to ``receiver``, delivered or not, in sender order."""
        ...


@dataclass
class InProcessLink:
    """All UAVs in one process; deliveries are decided when a message is published."""

    uav_ids: list[int]
    config: LinkConfig = field(default_factory=LinkConfig)

    def __post_init__(self) -> None:
        self._rng = random.Random(self.config.seed)
        self._inbox: dict[tuple[int, int], list[Delivery]] = {}

    def publish(self, sender: int, frame: int, data: bytes) -> None:
        for receiver in self.uav_ids:
            if receiver == sender:
                continue
            # Draw for every link even when the message is late anyway, so the loss process does not
            # depend on message sizes and sessions stay comparable across codecs.
            lost = self._rng.random() < self.config.loss_probability
            status, delay = self.config.fate(len(data), lost)
            delivery = Delivery(
                sender=sender,
                receiver=receiver,
                frame=frame,
                nbytes=len(data),
                status=status,
                delay_s=delay,
                data=data if status is DeliveryStatus.DELIVERED else None,
            )
            self._inbox.setdefault((receiver, frame), []).append(delivery)

    def collect(self, receiver: int, frame: int) -> list[Delivery]:
        deliveries = self._inbox.pop((receiver, frame), [])
        return sorted(deliveries, key=lambda d: d.sender)
