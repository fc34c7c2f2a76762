"""`rsdfm encode` and `rsdfm decode`, and what `rsdfm inspect` reads: the wire format from the command line.

``rsdfm encode f.npz --quant int8 | rsdfm decode - -o g.npz`` round-trips maps through real message bytes.
``-`` is stdin/stdout; output files are written to a temporary file and renamed, so a failed run never
destroys an existing file. A corrupt or malformed input is one line on stderr and exit 3.

`rsdfm inspect` is registered by :mod:`rsdfm.session.commands`, the layer that knows both plain and
session recordings; it describes a message or a plain recording with :func:`described_input` here, which
never imports torch. Like the wire format, these commands know no tensor names.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import os
import sys
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any

from rsdfm.errors import InputError, UsageError

if TYPE_CHECKING:
    import numpy as np

    from rsdfm.codec import Header, Message

# Grid resolution assumed when an .npz carries no grid: the paper's long range, 0.75 m per cell.
DEFAULT_RESOLUTION = 0.75


def register(subparsers: argparse._SubParsersAction) -> None:
    encode = subparsers.add_parser(
        "encode",
        help="encode BEV maps (.npz) into one wire message",
        description="Encode every [C, Y, X] array of an .npz (e.g. HLFDC's `high` [C, Y, X] and `low` "
        "[C, Y/M, X/M]) into one message; arrays named after a header field are the header: pose (3,), "
        "altitude, grid (5,), sender, seq, stamp_ns, window. Without a grid the maps are centred on the "
        f"sender at {DEFAULT_RESOLUTION} m per cell, sized to the largest map; without a window M is the "
        "largest map's rows over the smallest's; other fields default to 0.",
    )
    encode.add_argument("input", metavar="IN", help="input .npz, or - for stdin")
    encode.add_argument("-o", "--output", default="-", metavar="OUT", help="message file, or - for stdout")
    encode.add_argument("--quant", choices=("f32", "f16", "int8"), default="f32", help="tensor encoding")
    encode.add_argument(
        "--zstd", type=int, default=0, metavar="LEVEL", help="zstd level 1..22, 0 = uncompressed"
    )
    encode.set_defaults(handler=run_encode)

    decode = subparsers.add_parser(
        "decode",
        help="decode one wire message into an .npz",
        description="Verify and decode one message; the .npz holds its tensors and header keys.",
    )
    decode.add_argument("input", metavar="IN", help="message file, or - for stdin")
    decode.add_argument("-o", "--output", default="-", metavar="OUT.npz", help="output .npz, or - for stdout")
    decode.set_defaults(handler=run_decode)


# --- I/O ------------------------------------------------------------------------------------------


def read_input(path: str) -> bytes:
    """The bytes of a file, or of stdin for ``-``; a missing or unreadable file is an InputError."""
    if path == "-":
        return sys.stdin.buffer.read()
    try:
        return Path(path).read_bytes()
    except OSError as exc:
        raise InputError(f"cannot read {path}: {exc.strerror or exc}") from None


def write_output(path: str, data: bytes) -> None:
    """Write to stdout for ``-``, else atomically: a temporary file beside ``path``, then a rename."""
    if path == "-":
        if sys.stdout.isatty():
            raise UsageError("refusing to write binary data to a terminal; use -o FILE or a pipe")
        sys.stdout.buffer.write(data)
        sys.stdout.buffer.flush()
        return
    target = Path(path)
    try:
        fd, tmp = tempfile.mkstemp(dir=target.parent, prefix=f".{target.name}.", suffix=".tmp")
    except OSError as exc:
        raise InputError(f"cannot write {path}: {exc.strerror or exc}") from None
    try:
        with os.fdopen(fd, "wb") as file:
            file.write(data)
        os.replace(tmp, target)
    except BaseException as exc:
        Path(tmp).unlink(missing_ok=True)
        if isinstance(exc, OSError):
            raise InputError(f"cannot write {path}: {exc.strerror or exc}") from None
        raise


def _name(path: str) -> str:
    return "<stdin>" if path == "-" else path


# --- encode ---------------------------------------------------------------------------------------


def default_header_fields(maps: list[np.ndarray]) -> dict[str, Any]:
    """The header fields an .npz may leave out, from its ``[C, Y, X]`` maps (see `rsdfm encode --help`)."""
    by_cells = sorted(maps, key=lambda m: m.shape[1] * m.shape[2])
    rows, cols = by_cells[-1].shape[1:]
    half_x, half_y = cols * DEFAULT_RESOLUTION / 2, rows * DEFAULT_RESOLUTION / 2
    return {
        "sender": 0,
        "seq": 0,
        "stamp_ns": 0,
        "pose": (0.0, 0.0, 0.0),
        "altitude": 0.0,
        "grid": (-half_x, half_x, -half_y, half_y, DEFAULT_RESOLUTION),
        "window": max(rows // by_cells[0].shape[1], 1),
    }


def load_message_npz(data: bytes, name: str) -> tuple[dict[str, np.ndarray], Header]:
    """``(tensors, header)`` from the bytes of an .npz in the form `rsdfm decode` writes.

    Arrays named after a :class:`~rsdfm.codec.Header` field are the header, every other array a tensor;
    the crate checks both (at :class:`~rsdfm.codec.Header` and at encode). InputError if it is not an .npz,
    holds no ``[C, Y, X]`` map, or a header field is invalid.
    """
    import zipfile

    import numpy as np

    from rsdfm import codec

    try:
        with np.load(io.BytesIO(data), allow_pickle=False) as npz:
            arrays = {key: npz[key] for key in npz.files}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as exc:
        raise InputError(f"{name}: not a readable .npz ({exc})") from None
    tensors = {key: value for key, value in arrays.items() if key not in codec.Header.FIELDS}
    maps = [value for value in tensors.values() if value.ndim == 3]
    if not maps:
        raise InputError(f"{name}: no [C, Y, X] map (keys: {', '.join(sorted(arrays)) or 'none'})")
    given = {key: arrays[key].tolist() for key in codec.Header.FIELDS if key in arrays}
    with codec.codec_errors_as_input_errors(name):
        header = codec.Header(**(default_header_fields(maps) | given))
    return tensors, header


def run_encode(args: argparse.Namespace) -> int:
    from rsdfm import codec

    if not 0 <= args.zstd <= codec.MAX_ZSTD_LEVEL:
        raise UsageError(f"--zstd must be 0 (off) or a level in 1..{codec.MAX_ZSTD_LEVEL}, got {args.zstd}")
    name = _name(args.input)
    tensors, header = load_message_npz(read_input(args.input), name)
    with codec.codec_errors_as_input_errors(name):
        data = codec.encode(tensors, header, quant=args.quant, zstd_level=args.zstd)
    write_output(args.output, data)
    return 0


# --- decode ---------------------------------------------------------------------------------------


def message_npz_bytes(message: Message) -> bytes:
    """The .npz form of a decoded message: its tensors and its header fields, as `rsdfm encode` reads."""
    import numpy as np

    arrays = {**message.tensors, **{key: np.asarray(v) for key, v in message.header.as_dict().items()}}
    buffer = io.BytesIO()
    np.savez(buffer, **arrays)
    return buffer.getvalue()


def run_decode(args: argparse.Namespace) -> int:
    from rsdfm import codec

    name = _name(args.input)
    data = read_input(args.input)
    with codec.codec_errors_as_input_errors(name):
        message = codec.decode(data)
    write_output(args.output, message_npz_bytes(message))
    return 0


# --- what `rsdfm inspect` reads -------------------------------------------------------------------


def describe_message(data: bytes, name: str) -> dict[str, Any]:
    """Header fields, tensor table and sizes of one message (checksum verified, nothing dequantised).

    The size is also compared with the same channels in fp32 on the header's full-resolution grid: for
    HLFDC's ``high`` and ``low`` (C/2 channels each) that is the full fp32 BEV ``[C, Y, X]``, the paper's
    baseline of the transmission ratio.
    """
    from rsdfm import codec

    with codec.codec_errors_as_input_errors(name):
        message = codec.decode_header(data)
        rows, cols = codec.grid_shape(message.header.grid)
    tensors = [
        {"name": t_name, "dtype": dtype, "shape": list(shape), "payload_bytes": payload}
        for t_name, dtype, shape, payload in message.tensor_specs
    ]
    full_bev_bytes = 4 * sum(tensor["shape"][0] for tensor in tensors) * rows * cols or None
    return {
        "kind": "message",
        "file": name,
        "version": message.version,
        **message.header.as_dict(),
        "compressed": message.compressed,
        "tensors": tensors,
        "wire_bytes": message.nbytes,
        "full_bev_fp32_bytes": full_bev_bytes,
        "ratio_to_fp32_full_bev": message.nbytes / full_bev_bytes if full_bev_bytes else None,
    }


def describe_recording(path: str, name: str) -> dict[str, Any]:
    """Channels, message counts, bytes per sender, time range and metadata of an MCAP recording."""
    from rsdfm import codec

    with codec.codec_errors_as_input_errors(name):
        reader = codec.RecordingReader(path)
        senders: dict[int, dict[str, int]] = {}
        first = last = None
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
        "duration_s": (last - first) / 1e9 if first is not None else None,
        "metadata": metadata,
        "truncated": reader.truncated,
        "warnings": list(reader.warnings),
    }


@contextlib.contextmanager
def described_input(path: str) -> Iterator[tuple[dict[str, Any], Path | None]]:
    """``(description, recording)`` of a message or MCAP file, or of stdin for ``-``.

    ``recording`` is the path of the recording on disk while the context lasts (a piped one is spooled to
    a temporary file, as the reader opens a path), so a caller can read it further; None for a message.
    """
    from rsdfm import codec

    name = _name(path)
    if path == "-":
        data = read_input("-")
        if not data.startswith(codec.MCAP_MAGIC):
            yield describe_message(data, name), None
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
        yield describe_message(read_input(path), name), None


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
    if info["ratio_to_fp32_full_bev"] is not None:
        lines.append(
            f"  ratio to fp32 full BEV: {info['ratio_to_fp32_full_bev']:.4f} "
            f"({info['wire_bytes']} / {info['full_bev_fp32_bytes']} bytes)"
        )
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
