"""A real swarm (3 UAV processes and a recorder over Zenoh) with a rogue on its network.

One run serves every test here: during it, a rogue peer (this test process) publishes forged, replayed,
altered, misattributed, garbage and oversize messages on the UAVs' collaboration keys. The swarm must
refuse every one (each counted per receiver and reason, on `/uav/<id>/link` and in report.json), fuse
none, and still compute exactly the detections of the in-process session on the same frames.
"""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
from collections import Counter, defaultdict
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
import torch
from mcap.reader import make_reader

from rsdfm import cli, codec
from rsdfm.codec import auth
from rsdfm.data import Sample, make_dataset
from rsdfm.models.checkpoint import checkpoint_sha256, model_from_checkpoint
from rsdfm.models.message import uav_ids
from rsdfm.runtime import set_threads
from rsdfm.session.config import load_session_config
from rsdfm.session.demo import metrics_document, scene_indices
from rsdfm.session.link import InProcessLink
from rsdfm.session.recording import SessionRecorder
from rsdfm.session.replay import load_network_of, read_session, replay
from rsdfm.session.runner import run_session
from rsdfm.session.torch_network import TorchNetwork
from rsdfm.swarm.network import Arrival, Presence
from swarm_helpers import (
    Observer,
    bound_sockets,
    observer,
    save_tiny_checkpoint,
    session_config,
    swarm_run,
    write_session,
)

# Slow tier: a swarm of processes, each importing torch. Its waits are bounded by swarm_helpers.WAIT_S each,
# and a run has several, hence a timeout above pytest's default.
pytestmark = [pytest.mark.slow, pytest.mark.timeout(600)]

UAVS = 3
FRAMES = 6
MAX_MESSAGE_BYTES = 1 << 20
#: The fields of a Sample with one entry per UAV camera.
VIEWS = ("images", "intrinsics", "cam_to_world", "ground_pose", "altitude")


@dataclass
class RogueRun:
    out: Path
    config: Path
    keys: Path
    result: subprocess.CompletedProcess[str]
    tokens: set[str]
    sockets: dict[str, list[tuple[str, str]]]
    faults: int


def inject_faults(rogue: Observer, roster: codec.Roster) -> int:
    """Capture UAV 1's first message, wait until every UAV has fused that frame (its detections of that
    frame or a later one), then publish the faults on the collaboration keys; returns how many."""
    captured = rogue.wait_for(lambda i: isinstance(i, Arrival) and i.key == "rsdfm/uav/1/collab", "UAV 1")
    assert isinstance(captured, Arrival)
    frame = codec.open_signed(captured.payload, roster).seq
    done: set[int] = set()

    def fused(item: Arrival | Presence) -> bool:
        if isinstance(item, Arrival) and item.key.endswith("/detections"):
            signed = codec.open_signed(item.payload, roster)
            if signed.seq >= frame:
                done.add(signed.signer)
        return done == {1, 2, 3}

    rogue.wait_for(fused, f"every UAV's detections of frame {frame}")
    envelope = captured.payload
    bare = codec.open_signed(envelope, roster).body
    flipped = bytearray(envelope)
    flipped[len(flipped) // 2] ^= 0x01  # a byte of the payload
    faults = [
        (
            "rsdfm/uav/1/collab",
            auth.sign_message(bare, "uav/1/collab", codec.SigningKey.generate()),
        ),  # wrong key
        ("rsdfm/uav/1/collab", envelope),  # a valid message replayed
        ("rsdfm/uav/1/collab", bytes(flipped)),  # one byte changed
        ("rsdfm/uav/3/collab", envelope),  # UAV 1's message, sent as UAV 3's
        ("rsdfm/uav/2/collab", os.urandom(2000)),  # garbage
        ("rsdfm/uav/2/collab", bytes(MAX_MESSAGE_BYTES + 1)),  # oversize
    ]
    for key, payload in faults:
        rogue.node.put(key, payload, attachment=b'{"1": "delivered", "2": "delivered", "3": "delivered"}')
    return len(faults)


@pytest.fixture(scope="module")
def rogue_run(tmp_path_factory: pytest.TempPathFactory) -> RogueRun:
    root = tmp_path_factory.mktemp("swarm")
    checkpoint = save_tiny_checkpoint(root / "t.pt", "tiny-tasks")
    config = write_session(root / "session.yaml", session_config(checkpoint, FRAMES))
    keys = root / "keys"
    roster = auth.write_keys(keys, uav_ids(UAVS))
    flags = ["--uavs", str(UAVS), "--keys", str(keys), "--realtime", "on", "--quiet"]
    with swarm_run(root / "out", config, *flags, "--max-message-bytes", str(MAX_MESSAGE_BYTES)) as run:
        keys_of_tokens = ["rsdfm/uav/*/alive", "rsdfm/recorder/alive"]
        with observer(
            run.endpoints(), ["rsdfm/uav/*/collab", "rsdfm/uav/*/detections"], keys_of_tokens
        ) as rogue:
            tokens: set[str] = set()

            def everyone_up(item: Arrival | Presence) -> bool:
                if isinstance(item, Presence) and item.alive:
                    tokens.add(item.key)
                return len(tokens) == UAVS + 1

            rogue.wait_for(everyone_up, "every process's liveliness token")
            sockets = {name: bound_sockets(pid) for name, pid in run.pids().items()}
            faults = inject_faults(rogue, roster)
        result = run.finish()
    return RogueRun(root / "out", config, keys, result, tokens, sockets, faults)


def first_views(sample: Sample, count: int) -> Sample:
    """The sample as seen by the first ``count`` UAVs only: camera tensors and per-view targets."""

    def per_view(record: Any, shared: tuple[str, ...] = ()) -> Any:
        names = [f.name for f in dataclasses.fields(record) if f.name not in shared]
        return dataclasses.replace(record, **{name: getattr(record, name)[:count] for name in names})

    views = per_view(sample, shared=tuple(f.name for f in dataclasses.fields(sample) if f.name not in VIEWS))
    targets = {
        name: per_view(getattr(sample, name), shared=("time_valid",))
        for name in ("segmentation", "prediction")
        if getattr(sample, name) is not None
    }
    return dataclasses.replace(views, **targets)


@dataclass
class InProcess:
    detections: dict[str, Any]
    recording: Path
    metrics: dict[str, Any]


@pytest.fixture(scope="module")
def in_process(rogue_run: RogueRun, tmp_path_factory: pytest.TempPathFactory) -> InProcess:
    """The same session played by the in-process runner (`rsdfm demo`'s) with the same UAVs."""
    config = load_session_config(str(rogue_run.config))
    checkpoint = Path(config.checkpoint)
    model, run_config, _ = model_from_checkpoint(checkpoint)
    recording = tmp_path_factory.mktemp("in-process") / "session.mcap"
    threads = torch.get_num_threads()
    set_threads(run_config.train.num_threads)
    try:
        dataset = make_dataset(run_config, config.data, config.split)
        samples = [first_views(dataset[i], UAVS) for i in scene_indices(dataset, config)]
        link = InProcessLink(uav_ids(UAVS), config.link)
        with SessionRecorder(recording, config.to_dict(), checkpoint, checkpoint_sha256(checkpoint)) as rec:
            network = TorchNetwork(model, run_config)
            result = run_session(
                network, samples, link, rec, quant=config.quant, zstd_level=config.zstd_level
            )
    finally:
        torch.set_num_threads(threads)
    metrics = metrics_document(result, run_config, config, seconds=0.0)
    return InProcess(
        json.loads(json.dumps(result.detections_json())), recording, json.loads(json.dumps(metrics))
    )


def recorded_messages(path: Path) -> dict[str, list[tuple[int, bytes]]]:
    """Per topic, every message's ``(log time, bytes)``, sorted."""
    messages: dict[str, list[tuple[int, bytes]]] = defaultdict(list)
    with open(path, "rb") as file:
        for _, channel, message in make_reader(file).iter_messages():
            messages[channel.topic].append((message.log_time, message.data))
    return {topic: sorted(items) for topic, items in messages.items()}


def test_the_swarm_ran_to_completion(rogue_run: RogueRun) -> None:
    assert rogue_run.result.returncode == 0, rogue_run.result.stderr
    report = json.loads((rogue_run.out / "report.json").read_text())
    # The whole report in the message: this test has failed now and then under load (a UAV short of a
    # frame), and the report says which UAV missed which peer.
    assert report["complete"] and report["recorder"]["ending"] == "ok", report
    assert {uav: row["ending"] for uav, row in report["uavs"].items()} == {"1": "ok", "2": "ok", "3": "ok"}, (
        report
    )
    assert all(
        row["frames_completed"] == FRAMES and row["missing_from"] is None for row in report["uavs"].values()
    ), report
    assert (rogue_run.out / "session.mcap").is_file() and not list(rogue_run.out.glob("*.partial"))


def test_swarm_detections_equal_the_in_process_session(rogue_run: RogueRun, in_process: InProcess) -> None:
    swarm = json.loads((rogue_run.out / "detections.json").read_text())
    assert len(swarm["frames"]) == FRAMES
    assert swarm == in_process.detections


def test_swarm_metrics_are_the_in_process_sessions_for_detection_and_traffic(
    rogue_run: RogueRun, in_process: InProcess
) -> None:
    """`rsdfm demo`'s metrics.json, but for the segmentation and prediction scores: the UAVs do not send
    their instance ground truth to the recorder."""

    def comparable(metrics: dict[str, Any]) -> dict[str, Any]:
        rows = [*metrics["uavs"].values(), metrics["all"]]
        for row in rows:
            for mode in ("no_collab", "rsdfm"):
                row[mode]["long"].pop("seg", None)
                row[mode]["long"].pop("pred", None)
        return {key: value for key, value in metrics.items() if key != "seconds"}

    swarm = json.loads((rogue_run.out / "metrics.json").read_text())
    assert swarm["frames"] == FRAMES and swarm["seconds"] > 0
    assert "seg" in in_process.metrics["all"]["rsdfm"]["long"]  # a model with every task
    assert "seg" not in swarm["all"]["rsdfm"]["long"]
    assert comparable(swarm) == comparable(in_process.metrics)


def test_the_swarm_recording_is_the_in_process_sessions_byte_for_byte(
    rogue_run: RogueRun, in_process: InProcess
) -> None:
    """Every channel of `rsdfm demo`'s layout (messages, own BEVs, camera, poses, heat maps, boxes, and
    with seg + pred the instances and tracks) holds the same bytes; the link records differ only in
    what the swarm adds: sizes of signed envelopes, and the refused rogue messages."""
    swarm, reference = (
        recorded_messages(rogue_run.out / "session.mcap"),
        recorded_messages(in_process.recording),
    )
    assert set(swarm) == set(reference) and {"/uav/1/instances", "/uav/3/tracks"} <= set(swarm)
    links = {topic for topic in swarm if topic.endswith("/link")}
    assert {topic: swarm[topic] for topic in set(swarm) - links} == {
        topic: reference[topic] for topic in set(reference) - links
    }

    def outcomes(records: list[tuple[int, bytes]]) -> list[list[tuple[int, str, float]]]:
        return [
            [(d["sender"], d["status"], d["delay_s"]) for d in json.loads(data)["deliveries"]]
            for _, data in records
        ]

    assert {topic: outcomes(swarm[topic]) for topic in links} == {
        topic: outcomes(reference[topic]) for topic in links
    }


def test_replaying_the_swarm_recording_reproduces_its_detections(rogue_run: RogueRun) -> None:
    session = read_session(rogue_run.out / "session.mcap")
    frames = replay(session, load_network_of(session))
    assert (
        json.loads(json.dumps(frames))
        == json.loads((rogue_run.out / "detections.json").read_text())["frames"]
    )


def test_inspect_reads_the_swarm_recording(rogue_run: RogueRun, tmp_path: Path) -> None:
    assert cli.main(["inspect", str(rogue_run.out / "session.mcap"), "--json", str(tmp_path / "i.json")]) == 0
    session = json.loads((tmp_path / "i.json").read_text())["session"]
    assert session["frames_recovered"] == FRAMES and not session["truncated"]
    outcomes = session["link_outcomes_by_receiver"]
    assert outcomes == {str(uav): {"delivered": FRAMES * (UAVS - 1)} for uav in uav_ids(UAVS)}


def test_every_process_listens_on_the_loopback_only(rogue_run: RogueRun) -> None:
    assert set(rogue_run.sockets) == {"UAV 1", "UAV 2", "UAV 3", "recorder"}
    for name, sockets in rogue_run.sockets.items():
        assert sockets, f"{name} listens nowhere"
        assert all(protocol == "tcp" and address == "127.0.0.1" for protocol, address in sockets), (
            name,
            sockets,
        )


def test_each_uav_and_the_recorder_hold_a_liveliness_token(rogue_run: RogueRun) -> None:
    assert rogue_run.tokens == {
        "rsdfm/uav/1/alive",
        "rsdfm/uav/2/alive",
        "rsdfm/uav/3/alive",
        "rsdfm/recorder/alive",
    }


# What each receiver must have answered to the six faults, worked out from the checks' order
# (docs/wire-format.md §11): size, magic, signer in the receiver's roster, expected sender, signature,
# replay. A UAV trusts only its peers' keys, so to UAV 1 everything signed as UAV 1 has an unknown signer.
EXPECTED_REFUSALS = {
    "1": {"unknown_signer": 4, "unsigned": 1, "limit_exceeded": 1},
    "2": {"bad_signature": 2, "replay": 1, "sender_mismatch": 1, "unsigned": 1, "limit_exceeded": 1},
    "3": {"bad_signature": 2, "replay": 1, "sender_mismatch": 1, "unsigned": 1, "limit_exceeded": 1},
}


def test_every_rogue_message_is_refused_counted_and_recorded(rogue_run: RogueRun) -> None:
    assert sum(EXPECTED_REFUSALS["1"].values()) == rogue_run.faults
    report = json.loads((rogue_run.out / "report.json").read_text())
    assert {uav: row["rejected"] for uav, row in report["uavs"].items()} == EXPECTED_REFUSALS
    assert report["recorder"]["rejected"] == EXPECTED_REFUSALS["2"]
    recorded: dict[str, Counter[str]] = {uav: Counter() for uav in EXPECTED_REFUSALS}
    with open(rogue_run.out / "session.mcap", "rb") as file:
        from mcap.reader import make_reader

        for _, channel, message in make_reader(file).iter_messages(
            topics=[f"/uav/{u}/link" for u in (1, 2, 3)]
        ):
            receiver = channel.topic.split("/")[2]
            for rejection in json.loads(message.data)["rejected"]:
                recorded[receiver][rejection["reason"]] += 1
    assert {uav: dict(counts) for uav, counts in recorded.items()} == EXPECTED_REFUSALS


def test_no_rogue_message_was_fused(rogue_run: RogueRun) -> None:
    detections = json.loads((rogue_run.out / "detections.json").read_text())
    for frame in detections["frames"]:
        for uav, modes in frame["uavs"].items():
            assert modes["rsdfm"]["peers"] == [peer for peer in uav_ids(UAVS) if str(peer) != uav]
