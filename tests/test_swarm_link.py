"""The swarm's link without the model: SwarmLinks of three UAVs in this process, over real Zenoh sessions
on the loopback, exchanging small signed messages."""

from __future__ import annotations

import contextlib
import threading
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from rsdfm import codec
from rsdfm.codec import auth
from rsdfm.session.link import DeliveryStatus, LinkConfig
from rsdfm.swarm.config import SwarmConfig
from rsdfm.swarm.link import FrameClock, SwarmLink, rejection_reason, verdict_for
from rsdfm.swarm.membership import Beacon, Heartbeats, Status
from rsdfm.swarm.network import RECORDER, Node, free_ports, loopback_config

UAVS = (1, 2, 3)
FIRST_STAMP = 1_767_229_200_000_000_000
FRAME_NS = 500_000_000


def bare_message(sender: int, frame: int) -> bytes:
    header = codec.Header(
        sender=sender,
        seq=frame,
        stamp_ns=FIRST_STAMP + frame * FRAME_NS,
        pose=(float(sender), 0.0, 0.0),
        altitude=30.0,
        grid=(-6.0, 6.0, -6.0, 6.0, 1.5),
        window=4,
    )
    maps = np.full((2, 8, 8), float(sender * 100 + frame), np.float32)
    return codec.encode({"high": maps, "low": maps[:, :2, :2]}, header)


@dataclass
class Trio:
    """The links of UAVs 1..3; ``processes[uav]`` holds what UAV ``uav`` runs (its node and heartbeats)."""

    links: dict[int, SwarmLink]
    processes: dict[int, contextlib.ExitStack]

    def silence(self, uav: int) -> None:
        """UAV ``uav`` stops: no heartbeat, no message, its Zenoh session closed."""
        self.processes[uav].close()


@contextlib.contextmanager
def three_links(tmp_path: Path, link: LinkConfig) -> Iterator[Trio]:
    """Links of UAVs 1..3, each with its heartbeats, plus a node that only sends the heartbeats of a
    recorder that hears everybody (they wait for it); the swarm has assembled when this yields."""
    auth.write_keys(tmp_path, UAVS)
    roster = auth.load_roster(auth.roster_path(tmp_path))
    recorder_key = codec.SigningKey.generate()
    ports = free_ports(len(UAVS) + 1)
    swarm = SwarmConfig(uavs=len(UAVS), peer_timeout_s=30.0)
    with contextlib.ExitStack() as stack:
        processes = {member: stack.enter_context(contextlib.ExitStack()) for member in (*UAVS, RECORDER)}
        nodes = {
            member: processes[member].enter_context(
                Node(loopback_config(port, [p for p in ports if p != port]), 5.0)
            )
            for member, port in zip((*UAVS, RECORDER), ports, strict=True)
        }
        recorder = Heartbeats(nodes[RECORDER], RECORDER, recorder_key)
        processes[RECORDER].enter_context(Beacon(lambda: Status(UAVS), recorder.send))
        links = {}
        for uav in UAVS:
            key = auth.load_signing_key(auth.key_path(tmp_path, uav))
            links[uav] = SwarmLink(
                nodes[uav],
                uav,
                UAVS,
                key,
                roster,
                recorder_key.public_key,
                link,
                swarm,
                FrameClock(realtime=False),
                threading.Event(),
            )
            nodes[uav].announce(f"rsdfm/uav/{uav}/alive")
            heartbeats = Heartbeats(nodes[uav], uav, key)
            processes[uav].enter_context(Beacon(links[uav].membership.status, heartbeats.send))
        # Each waits on its own thread, as each UAV in its process: a link hears only while it waits.
        with ThreadPoolExecutor(len(UAVS)) as pool:
            starts = list(pool.map(SwarmLink.wait_for_swarm, links.values(), timeout=60))
        assert len(set(starts)) == 1  # one agreed start, computed by each from the same signed values
        yield Trio(links, processes)


def play_frame(links: dict[int, SwarmLink], frame: int) -> dict[int, list]:
    for uav, link in links.items():
        link.publish(uav, frame, bare_message(uav, frame))
    return {uav: link.collect(uav, frame) for uav, link in links.items()}


def test_each_receiver_gets_the_senders_verdict_and_only_delivered_messages(tmp_path: Path) -> None:
    config = LinkConfig(loss_probability=0.5, seed=11)
    statuses = []
    with three_links(tmp_path, config) as trio:
        links = trio.links
        for frame in range(6):
            collected = play_frame(links, frame)
            for receiver, deliveries in collected.items():
                assert [d.sender for d in deliveries] == [u for u in UAVS if u != receiver]
                for delivery in deliveries:
                    sender = links[delivery.sender]
                    # What the sender decided for this directed link, from the size it signed.
                    assert delivery.status is sender.fates(delivery.sender, frame, delivery.nbytes)[receiver]
                    if delivery.status is DeliveryStatus.DELIVERED:
                        assert delivery.data == bare_message(delivery.sender, frame)
                    else:
                        assert delivery.data is None
                    statuses.append(delivery.status)
            assert all(link.absent() == [] and link.take_rejected() == [] for link in links.values())
    # 36 directed links, each lost with probability ½: both outcomes occur (P(all the same) = 2^-35).
    assert {DeliveryStatus.LOST, DeliveryStatus.DELIVERED} == set(statuses)


def test_a_message_slower_than_the_deadline_is_late_and_not_handed_over(tmp_path: Path) -> None:
    # 1 kB/s: a message of a few hundred bytes takes longer than the 0.1 s deadline.
    with three_links(tmp_path, LinkConfig(bandwidth_bytes_per_s=1000.0, deadline_s=0.1)) as trio:
        links = trio.links
        for deliveries in play_frame(links, 0).values():
            assert [(d.status, d.data) for d in deliveries] == [(DeliveryStatus.LATE, None)] * 2
            assert all(d.delay_s == pytest.approx(d.nbytes / 1000.0) for d in deliveries)


def test_a_peer_whose_token_is_gone_is_not_waited_for(tmp_path: Path) -> None:
    with three_links(tmp_path, LinkConfig()) as trio:
        links = trio.links
        play_frame(links, 0)
        trio.silence(3)
        survivors = {uav: links[uav] for uav in (1, 2)}
        collected = play_frame(survivors, 1)
        for uav, deliveries in collected.items():
            assert [d.sender for d in deliveries] == [3 - uav]
            assert survivors[uav].absent() == [3] and survivors[uav].down() == [3]
            assert survivors[uav].down_since == {3: 1}


def test_refused_messages_are_never_handed_over(tmp_path: Path) -> None:
    with three_links(tmp_path, LinkConfig()) as trio:
        links = trio.links
        play_frame(links, 0)
        rogue = links[3].node
        stolen = auth.sign_message(bare_message(1, 1), "uav/1/collab", codec.SigningKey.generate())
        # The forger claims the message was delivered: the attachment never decides what is fused.
        rogue.put("rsdfm/uav/1/collab", stolen, attachment=b'{"2": "delivered"}')
        rogue.put("rsdfm/uav/1/collab", b"\x00" * 100)
        links[1].publish(1, 1, bare_message(1, 1))
        links[3].publish(3, 1, bare_message(3, 1))
        deliveries = links[2].collect(2, 1)
        assert [(d.sender, d.data) for d in deliveries] == [(1, bare_message(1, 1)), (3, bare_message(3, 1))]
        refused = links[2].take_rejected()
        assert sorted((r.sender, r.reason) for r in refused) == [(1, "bad_signature"), (1, "unsigned")]
        assert links[2].rejections == {"bad_signature": 1, "unsigned": 1}


def test_rejection_reasons_name_the_failed_check() -> None:
    assert rejection_reason(codec.TruncatedError("x")) == "truncated"
    assert rejection_reason(codec.LimitExceededError("x")) == "limit_exceeded"
    assert rejection_reason(codec.InvalidMessageError("x")) == "invalid_message"
    with pytest.raises(codec.AuthenticationError) as refused:
        codec.open_signed(b"junk", codec.Roster({}))
    assert rejection_reason(refused.value) == "unsigned"


@pytest.mark.parametrize(
    ("attachment", "status"),
    [
        (b'{"2": "lost", "3": "late"}', DeliveryStatus.LOST),
        (b'{"3": "late"}', DeliveryStatus.DELIVERED),
        (None, DeliveryStatus.DELIVERED),
        (b"[1, 2]", DeliveryStatus.DELIVERED),
        (b'{"2": "eaten"}', DeliveryStatus.DELIVERED),
        (b"\xff", DeliveryStatus.DELIVERED),
    ],
)
def test_a_missing_or_unreadable_verdict_means_delivered(attachment: bytes | None, status) -> None:
    assert verdict_for(attachment, 2) is status
