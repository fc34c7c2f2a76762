"""MCAP recordings: read back by PyPI's `mcap` (an independent reader) and by ours, also after truncation."""

from __future__ import annotations

import io
import json
import struct
import warnings
from pathlib import Path

import numpy as np
import pytest
from mcap.exceptions import EndOfFile
from mcap.reader import NonSeekingReader, make_reader

from conftest import REPO
from rsdfm import codec

GRID = (-12.0, 12.0, -6.0, 12.0, 0.75)
SENDERS = (0, 1, 5)
METADATA = {"config": json.dumps({"uavs": 3, "grid": list(GRID)}), "seed": "7"}
POSE_SCHEMA = json.dumps({"type": "object", "properties": {"x": {"type": "number"}}})
SPEC = REPO / "docs" / "wire-format.md"
CRATE_SPEC = REPO / "crates" / "rsdfm-codec" / "wire-format.md"  # what the crate ships and embeds


def write_session(
    path: Path, frames: int, channels: int = 4, chunk_size: int = 1 << 20
) -> list[tuple[int, int, bytes]]:
    """Record ``frames`` frames of three senders plus a JSON channel; returns the (sender, time, bytes)."""
    rng = np.random.default_rng(3)
    written = []
    with codec.Recorder(str(path), METADATA, name="test-session", chunk_size=chunk_size) as recorder:
        recorder.add_metadata("run", {"purpose": "test"})
        for frame in range(frames):
            frame_ns = 1_000_000_000 + frame * 100_000_000
            for sender in SENDERS:
                tensors = {
                    "high": rng.standard_normal((channels, 24, 32)).astype(np.float32),
                    "low": rng.standard_normal((channels, 6, 8)).astype(np.float32),
                }
                header = codec.Header(
                    sender=sender,
                    seq=frame,
                    stamp_ns=frame_ns,
                    pose=(float(sender), 0.0, 0.1 * frame),
                    altitude=60.0,
                    grid=GRID,
                    window=4,
                )
                data = codec.encode(tensors, header)
                log_time = frame_ns + sender * 1000
                recorder.write(data, log_time)
                written.append((sender, log_time, data))
            # Logged after the frame's messages: file order is log-time order, so chunks cover disjoint times.
            pose_json = json.dumps({"x": frame}).encode()
            recorder.write_json("/uav/poses", "test.Poses", POSE_SCHEMA, pose_json, frame_ns + 10_000)
    return written


def test_the_docs_spec_is_the_crates_spec() -> None:
    assert SPEC.read_bytes() == CRATE_SPEC.read_bytes(), f"{SPEC} and {CRATE_SPEC} differ: copy one over"


def test_pypi_mcap_reads_every_message_channel_and_metadata(tmp_path: Path) -> None:
    path = tmp_path / "session.mcap"
    written = write_session(path, frames=5)
    with path.open("rb") as file:
        reader = make_reader(file, validate_crcs=True)
        records = list(reader.iter_messages(log_time_order=True))
        metadata = {record.name: dict(record.metadata) for record in reader.iter_metadata()}
        summary = reader.get_summary()

    collab = [(channel.topic, message.log_time, message.data) for _, channel, message in records]
    collab = [(t, time, data) for t, time, data in collab if t != "/uav/poses"]
    assert collab == [(codec.collab_topic(sender), time, data) for sender, time, data in written]

    topics = {channel.topic: channel for channel in summary.channels.values()}
    assert set(topics) == {*(codec.collab_topic(s) for s in SENDERS), "/uav/poses"}
    for sender in SENDERS:
        channel = topics[codec.collab_topic(sender)]
        assert channel.message_encoding == codec.MESSAGE_ENCODING
        schema = summary.schemas[channel.schema_id]
        assert (schema.name, schema.encoding) == ("rsdfm.CollabMessage", "rsdfm-wire-spec")
        assert schema.data.decode() == SPEC.read_text()  # the schema is the spec (docs/design.md §7)
    poses = topics["/uav/poses"]
    assert poses.message_encoding == "json"
    assert summary.schemas[poses.schema_id].name == "test.Poses"
    assert summary.schemas[poses.schema_id].encoding == "jsonschema"
    pose_messages = [json.loads(m.data) for _, c, m in records if c.topic == "/uav/poses"]
    assert pose_messages == [{"x": frame} for frame in range(5)]
    assert summary.chunk_indexes and all(index.compression == "zstd" for index in summary.chunk_indexes)

    assert metadata == {"test-session": METADATA, "run": {"purpose": "test"}}


def test_our_reader_agrees_and_skips_other_channels(tmp_path: Path) -> None:
    path = tmp_path / "session.mcap"
    written = write_session(path, frames=3)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert list(codec.read_recording(path)) == written
    reader = codec.RecordingReader(str(path))
    counts = {channel["topic"]: channel["count"] for channel in reader.channels}
    assert counts == {**{codec.collab_topic(s): 3 for s in SENDERS}, "/uav/poses": 3}
    assert not reader.truncated
    assert reader.metadata == {"test-session": METADATA, "run": {"purpose": "test"}}
    for _, _, data in written:
        assert codec.decode(data).header.grid == GRID


def reference_read(data: bytes) -> tuple[list[tuple[int, int, bytes]], type[Exception]]:
    """The collaboration messages PyPI's linear reader yields from a cut-off file, and how it stops.

    It yields each chunk's messages once the whole chunk record is read, then stops at the cut with
    ``EndOfFile`` where a read finds no byte left, or ``struct.error`` where the cut splits a fixed-width
    field; anything else it raises fails the test.
    """
    read = []
    try:
        for _, channel, message in NonSeekingReader(io.BytesIO(data)).iter_messages(log_time_order=False):
            sender = codec.sender_of_topic(channel.topic)
            if sender is not None:
                read.append((sender, message.log_time, message.data))
    except (EndOfFile, struct.error) as stop:
        return read, type(stop)
    raise AssertionError("the reference reader read a cut-off file to its end")


def test_truncated_file_yields_every_complete_chunk_then_warns(tmp_path: Path) -> None:
    path = tmp_path / "session.mcap"
    written = write_session(path, frames=40, channels=16)  # ~3.6 MB of barely compressible floats
    full = path.read_bytes()
    with path.open("rb") as file:
        chunks = sorted(make_reader(file).get_summary().chunk_indexes, key=lambda c: c.chunk_start_offset)
    assert len(chunks) >= 3, "the test needs several chunks"

    def complete_before(cut: int) -> int:
        """Collaboration messages in the chunks that end at or before ``cut``."""
        ends = [c.message_end_time for c in chunks if c.chunk_start_offset + c.chunk_length <= cut]
        return sum(1 for _, time, _ in written if ends and time <= max(ends))

    rng = np.random.default_rng(11)
    boundaries = [c.chunk_start_offset + c.chunk_length for c in chunks]
    cuts = {*range(0, 40, 3), *rng.integers(0, len(full), size=25).tolist()}
    cuts |= {b + d for b in boundaries for d in (-1, 0, 1)}
    cut_path = tmp_path / "cut.mcap"
    for cut in sorted(c for c in cuts if 0 <= c < len(full)):
        cut_path.write_bytes(full[:cut])
        with pytest.warns(codec.TruncatedRecordingWarning):
            read = list(codec.read_recording(cut_path))
        assert read == written[: len(read)], cut
        assert len(read) == complete_before(cut), cut
        reference, stop = reference_read(full[:cut])
        assert read == reference, cut
        if cut == 0 or any(abs(cut - b) <= 1 for b in boundaries):
            assert stop is EndOfFile, cut  # no byte left of the next record's opcode or length
        elif cut < len(codec.MCAP_MAGIC):
            assert stop is struct.error, cut  # part of the magic


def test_damaged_chunk_warns_and_every_other_message_is_read(tmp_path: Path) -> None:
    path = tmp_path / "session.mcap"
    written = write_session(path, frames=6, chunk_size=20_000)  # ~13 kB messages: a few per chunk
    data = bytearray(path.read_bytes())
    with path.open("rb") as file:
        chunks = sorted(make_reader(file).get_summary().chunk_indexes, key=lambda c: c.chunk_start_offset)
    assert len(chunks) >= 3, "the test needs several chunks"
    middle = chunks[len(chunks) // 2]
    data[middle.chunk_start_offset + middle.chunk_length // 2] ^= 0xFF  # inside its compressed records
    path.write_bytes(bytes(data))
    with pytest.warns(codec.DamagedRecordingWarning, match="damaged chunk"):
        read = list(codec.read_recording(path))
    kept = [m for m in written if not middle.message_start_time <= m[1] <= middle.message_end_time]
    assert len(kept) < len(written)
    assert read == kept
    assert not codec.RecordingReader(str(path)).truncated


def test_not_a_recording_is_a_recording_error(tmp_path: Path) -> None:
    path = tmp_path / "noise.mcap"
    path.write_bytes(b"this is not an MCAP file at all" * 10)
    with pytest.raises(codec.RecordingError):
        list(codec.read_recording(path))
    with pytest.raises(codec.RecordingError):
        list(codec.read_recording(tmp_path / "missing.mcap"))
