"""What `rsdfm inspect` shows of a message, a signed envelope or an MCAP recording (no torch).

A message: its header, tensor table, sparse maps, sizes and the ratio to the same channels in fp32 on its
grid. A signed envelope (``docs/wire-format.md`` §11): its signer, channel, seq, stamp and content,
whether its signature was checked (against a roster, by the crate), and the message inside it. A
recording: channels, message counts, bytes per sender, time range, metadata, and whether it was cut off.
Higher layers add their own parts (a session recording's link outcomes) to these descriptions.
"""

from __future__ import annotations

import contextlib
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any

from rsdfm.errors import InputError

if TYPE_CHECKING:
    from rsdfm.codec.auth import Roster


def describe_message(data: bytes, name: str) -> dict[str, Any]:
    """Header fields, tensor table, sparse maps and sizes of one message (checksum verified, nothing
    dequantised).

    The size is also compared with the same map channels in fp32 on the header's full-resolution grid —
    the channels of every ``[C, Y, X]`` tensor and of every sparse map; box lists, images and handshake
    vectors are no maps. For HLFDC's ``high`` and ``low`` (C/2 channels each) that is the full fp32 BEV
    ``[C, Y, X]``, the paper's baseline of the transmission ratio; for a sparse map, its dense map.
    """
    from rsdfm import codec

    with codec.codec_errors_as_input_errors(name):
        message = codec.decode_header(data)
        rows, cols = codec.grid_shape(message.header.grid)
    tensors: list[dict[str, Any]] = [
        {"name": t_name, "dtype": dtype, "shape": list(shape), "payload_bytes": payload}
        for t_name, dtype, shape, payload in message.tensor_specs
    ]
    dtypes = {tensor["name"]: tensor["dtype"] for tensor in tensors}
    sparse_maps: list[dict[str, Any]] = [
        {
            "name": map_name,
            "channels": channels,
            "cells": count,
            "grid_cells": rows * cols,
            "density": count / (rows * cols),
            "form": "bitmap" if dtypes[map_name + codec.CELLS_SUFFIX] == "bits" else "indices",
        }
        for map_name, channels, count in message.sparse_maps
    ]
    map_channels = sum(t["shape"][0] for t in tensors if len(t["shape"]) == 3)
    map_channels += sum(channels for _, channels, _ in message.sparse_maps)
    full_bev_bytes = 4 * map_channels * rows * cols or None
    return {
        "kind": "message",
        "file": name,
        "version": message.version,
        **message.header.as_dict(),
        "compressed": message.compressed,
        "tensors": tensors,
        "sparse_maps": sparse_maps,
        "wire_bytes": message.nbytes,
        "full_bev_fp32_bytes": full_bev_bytes,
        "ratio_to_fp32_full_bev": message.nbytes / full_bev_bytes if full_bev_bytes else None,
    }


def describe_envelope(data: bytes, name: str, roster: Roster | None = None) -> dict[str, Any]:
    """Signer, channel, seq, stamp and content of a signed envelope, and what it carries: for a message
    its :func:`describe_message`, for a record its size.

    With ``roster`` the crate verifies the envelope first (signature, signer, body) and the fields are the
    verified ones; without, they are what the bytes say (the crate checks their layout only) and
    ``verified`` is False.
    """
    from rsdfm import codec

    fields: dict[str, Any]
    with codec.codec_errors_as_input_errors(name):
        if roster is not None:
            signed = codec.auth.open_signed(data, roster)
            keys = ("content", "channel", "signer", "seq", "stamp_ns", "session", "body")
            fields = {key: getattr(signed, key) for key in keys}
        else:
            fields = dict(codec.envelope_fields(data))
    body = fields.pop("body")
    fields["session"] = fields["session"].hex()
    inner = (
        describe_message(body, f"{name} (body)")
        if fields["content"] == "message"
        else {"kind": "record", "record_bytes": len(body)}
    )
    return {
        "kind": "envelope",
        "file": name,
        **fields,
        "verified": roster is not None,
        "envelope_bytes": len(data),
        "body": inner,
    }


def describe_recording(path: str, name: str) -> dict[str, Any]:
    """Channels, message counts, bytes per sender, time range and metadata of an MCAP recording."""
    from rsdfm import codec

    with codec.codec_errors_as_input_errors(name):
        reader = codec.RecordingReader(path)
        senders: dict[int, dict[str, int]] = {}
        first: int | None = None
        last: int | None = None
        count = 0
        for topic, log_time_ns, data in reader:
            count += 1
            first = log_time_ns if first is None else min(first, log_time_ns)
            last = log_time_ns if last is None else max(last, log_time_ns)
            sender = codec.sender_of_topic(topic)
            if sender is not None:
                stats = senders.setdefault(sender, {"messages": 0, "bytes": 0})
                stats["messages"] += 1
                stats["bytes"] += len(data)
        channels = [dict(channel) for channel in reader.channels]
        metadata = {key: dict(values) for key, values in reader.metadata.items()}
    return {
        "kind": "recording",
        "file": name,
        "file_bytes": Path(path).stat().st_size,
        "channels": channels,
        "messages": count,
        "senders": {str(sender): stats for sender, stats in sorted(senders.items())},
        "time_range_ns": [first, last] if first is not None else None,
        "duration_s": (last - first) / 1e9 if first is not None and last is not None else None,
        "metadata": metadata,
        "truncated": reader.truncated,
        "warnings": list(reader.warnings),
    }


def describe_bytes(data: bytes, name: str, roster: Roster | None = None) -> dict[str, Any]:
    """The description of one message or signed envelope (``roster``: verify an envelope against it)."""
    from rsdfm import codec

    if data.startswith(codec.auth.SIGNED_MAGIC):
        return describe_envelope(data, name, roster)
    return describe_message(data, name)


@contextlib.contextmanager
def described_input(
    path: str, piped: bytes | None = None, roster: Roster | None = None
) -> Iterator[tuple[dict[str, Any], Path | None]]:
    """``(description, recording)`` of a message, signed envelope or MCAP file at ``path``, or of the
    bytes ``piped`` in (e.g. stdin; ``path`` then only names them); ``roster`` verifies an envelope.

    ``recording`` is the path of the recording on disk while the context lasts (piped bytes are spooled
    to a temporary file, as the reader opens a path), so a caller can read it further; None otherwise.
    """
    from rsdfm import codec

    name = path
    if piped is not None:
        data = piped
        if not data.startswith(codec.MCAP_MAGIC):
            yield describe_bytes(data, name, roster), None
            return
        with tempfile.NamedTemporaryFile(suffix=".mcap") as spool:
            spool.write(data)
            spool.flush()
            yield describe_recording(spool.name, name), Path(spool.name)
        return
    try:
        with open(path, "rb") as file:
            head = file.read(len(codec.MCAP_MAGIC))
    except OSError as exc:
        raise InputError(f"cannot read {path}: {exc.strerror or exc}") from None
    if head == codec.MCAP_MAGIC:
        yield describe_recording(path, name), Path(path)
    else:
        yield describe_bytes(Path(path).read_bytes(), name, roster), None


def message_table(info: dict[str, Any]) -> str:
    """The human form of :func:`describe_message`'s result."""
    from rsdfm.codec import Header

    lines = [f"message {info['file']}  (format v{info['version']}, {info['wire_bytes']} bytes on the wire)"]
    for key in (*Header.FIELDS, "compressed"):
        lines.append(f"  {key:<12} {info[key]}")
    lines.append(f"  {'tensor':<8} {'dtype':<6} {'shape':<18} {'payload bytes':>13}")
    for tensor in info["tensors"]:
        shape = "×".join(map(str, tensor["shape"]))
        lines.append(f"  {tensor['name']:<8} {tensor['dtype']:<6} {shape:<18} {tensor['payload_bytes']:>13}")
    for sparse in info["sparse_maps"]:
        form = "a bitmap" if sparse["form"] == "bitmap" else "an index list"
        lines.append(
            f"  sparse map {sparse['name']}: {sparse['channels']} channels at {sparse['cells']} of "
            f"{sparse['grid_cells']} cells ({100 * sparse['density']:.1f} %), cells as {form}"
        )
    if info["ratio_to_fp32_full_bev"] is not None:
        lines.append(
            f"  ratio to fp32 full BEV: {info['ratio_to_fp32_full_bev']:.4f} "
            f"({info['wire_bytes']} / {info['full_bev_fp32_bytes']} bytes)"
        )
    return "\n".join(lines)


def envelope_table(info: dict[str, Any]) -> str:
    """The human form of :func:`describe_envelope`'s result, the message inside it indented."""
    checked = "signature verified" if info["verified"] else "signature NOT checked (pass --verify ROSTER)"
    lines = [f"signed envelope {info['file']}  ({info['envelope_bytes']} bytes, {checked})"]
    for key in ("signer", "channel", "seq", "stamp_ns", "content"):
        lines.append(f"  {key:<12} {info[key]}")
    body = info["body"]
    if body["kind"] == "message":
        lines.extend(f"  {line}" for line in message_table(body).splitlines())
    else:
        lines.append(f"  record of {body['record_bytes']} bytes")
    return "\n".join(lines)


def recording_table(info: dict[str, Any]) -> str:
    """The human form of :func:`describe_recording`'s result."""
    state = "TRUNCATED (read up to the last complete chunk)" if info["truncated"] else "complete"
    lines = [f"recording {info['file']}  ({info['file_bytes']} bytes, {info['messages']} messages, {state})"]
    if info["time_range_ns"]:
        start, end = info["time_range_ns"]
        lines.append(f"  time range   {start} .. {end} ns ({info['duration_s']:.3f} s)")
    lines.append(f"  {'channel':<28} {'schema':<24} {'encoding':<18} {'messages':>8}")
    for channel in info["channels"]:
        lines.append(
            f"  {channel['topic']:<28} {channel['schema_name']:<24} {channel['message_encoding']:<18} "
            f"{channel['count']:>8}"
        )
    for sender, stats in info["senders"].items():
        mean = stats["bytes"] / stats["messages"]
        lines.append(
            f"  sender {sender:<6} {stats['messages']:>6} messages {stats['bytes']:>12} bytes "
            f"({mean:.0f}/msg)"
        )
    lines.extend(f"  metadata {key}: {values}" for key, values in info["metadata"].items())
    lines.extend(f"  warning: {warning}" for warning in info["warnings"])
    return "\n".join(lines)
