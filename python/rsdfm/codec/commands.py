"""`rsdfm encode`, `rsdfm decode` and `rsdfm inspect`: the wire format from the command line.

``rsdfm encode f.npz --quant int8 | rsdfm decode - -o g.npz`` round-trips a map pair through real message
bytes. ``-`` is stdin/stdout; output files are written to a temporary file and renamed, so a failed run
never destroys an existing file. A corrupt or malformed input is one line on stderr and exit 3.
"""

from __future__ import annotations

import argparse
import io
import json
import os
import sys
import tempfile
from pathlib import Path
from typing import Any

from rsdfm.errors import InputError, UsageError

# Header keys of the .npz form of a message, besides its tensors (written back by `decode`).
HEADER_KEYS = ("pose", "altitude", "grid", "sender", "seq", "stamp_ns", "window")
# Grid resolution assumed when an .npz carries no grid: the paper's long range, 0.75 m per cell.
DEFAULT_RESOLUTION = 0.75


def register(subparsers: argparse._SubParsersAction) -> None:
    encode = subparsers.add_parser(
        "encode",
        help="encode BEV maps (.npz) into one wire message",
        description="Encode the maps `high` [C, Y, X] and `low` [C, Y/M, X/M] of an .npz into one message. "
        "Optional keys: pose (3,), altitude, grid (5,), sender, seq, stamp_ns, window; without a grid the "
        f"maps are centred on the sender at {DEFAULT_RESOLUTION} m per cell, without a window M = Y / Y_low.",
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

    inspect = subparsers.add_parser(
        "inspect",
        help="describe a message or an MCAP recording",
        description="A message: header, tensors, byte sizes and the ratio to an fp32 full BEV "
        "(C = 2·C_high channels). A recording: channels, message counts, bytes per sender, time range.",
    )
    inspect.add_argument("input", metavar="FILE", help="message or .mcap file, or - for stdin")
    inspect.add_argument("--json", action="store_true", help="print JSON instead of a table")
    inspect.set_defaults(handler=run_inspect)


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


def load_message_npz(data: bytes, name: str) -> tuple[dict[str, Any], dict[str, Any]]:
    """``(tensors, header kwargs of rsdfm.codec.encode)`` from the bytes of an .npz; InputError if wrong."""
    import zipfile

    import numpy as np

    try:
        with np.load(io.BytesIO(data), allow_pickle=False) as npz:
            arrays = {key: npz[key] for key in npz.files}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as exc:
        raise InputError(f"{name}: not a readable .npz ({exc})") from None

    for key in ("high", "low"):
        if key not in arrays:
            raise InputError(f"{name}: missing array {key!r} (keys: {', '.join(sorted(arrays)) or 'none'})")
    tensors = {key: value for key, value in arrays.items() if key not in HEADER_KEYS}
    for key, value in tensors.items():
        if value.ndim != 3 or value.dtype.kind not in "fiu":
            raise InputError(
                f"{name}: {key!r} must be a numeric [C, Y, X] array, got {value.dtype} {value.shape}"
            )
    high, low = tensors["high"], tensors["low"]
    channels, rows, cols = high.shape

    def scalar(key: str, default: Any, kind: str) -> Any:
        if key not in arrays:
            return default
        value = arrays[key]
        if value.size != 1 or value.dtype.kind not in kind:
            expected = "an integer" if kind == "iu" else "a number"
            raise InputError(f"{name}: {key!r} must be {expected}, got {value.dtype} {value.shape}")
        return value.reshape(()).item()

    def vector(key: str, default: tuple[float, ...]) -> tuple[float, ...]:
        if key not in arrays:
            return default
        value = arrays[key]
        if value.shape != (len(default),) or value.dtype.kind not in "fiu":
            raise InputError(
                f"{name}: {key!r} must be {len(default)} numbers, got {value.dtype} {value.shape}"
            )
        return tuple(float(v) for v in value)

    half_x, half_y = cols * DEFAULT_RESOLUTION / 2, rows * DEFAULT_RESOLUTION / 2
    grid = vector("grid", (-half_x, half_x, -half_y, half_y, DEFAULT_RESOLUTION))
    window = scalar("window", rows // low.shape[1] if low.ndim == 3 and low.shape[1] else 0, "iu")
    if window <= 0 or rows % window or cols % window:
        raise InputError(f"{name}: window {window} does not divide the {rows}×{cols} grid of 'high'")
    expected_low = (channels, rows // window, cols // window)
    if low.shape != expected_low:
        raise InputError(
            f"{name}: 'low' must be high's grid / window {window}, i.e. {list(expected_low)}, "
            f"got {list(low.shape)}"
        )
    header = {
        "sender": scalar("sender", 0, "iu"),
        "seq": scalar("seq", 0, "iu"),
        "stamp_ns": scalar("stamp_ns", 0, "iu"),
        "pose": vector("pose", (0.0, 0.0, 0.0)),
        "altitude": float(scalar("altitude", 0.0, "fiu")),
        "grid": grid,
        "window": window,
    }
    from rsdfm.codec import grid_shape

    try:
        grid_cells = grid_shape(grid)
    except ValueError as exc:
        raise InputError(f"{name}: {exc}") from None
    if grid_cells != (rows, cols):
        raise InputError(
            f"{name}: grid {grid} is {grid_cells[0]}×{grid_cells[1]} cells but 'high' is {rows}×{cols}"
        )
    return tensors, header


def run_encode(args: argparse.Namespace) -> int:
    from rsdfm import codec

    if not 0 <= args.zstd <= codec.MAX_ZSTD_LEVEL:
        raise UsageError(f"--zstd must be 0 (off) or a level in 1..{codec.MAX_ZSTD_LEVEL}, got {args.zstd}")
    name = _name(args.input)
    tensors, header = load_message_npz(read_input(args.input), name)
    with codec.codec_errors_as_input_errors(name):
        data = codec.encode(tensors, **header, quant=args.quant, zstd_level=args.zstd)
    write_output(args.output, data)
    return 0


# --- decode ---------------------------------------------------------------------------------------


def message_npz_bytes(message: Any) -> bytes:
    """The .npz form of a decoded message: its tensors and the header keys `rsdfm encode` reads."""
    import numpy as np

    arrays: dict[str, Any] = dict(message.tensors)
    arrays.update(
        pose=np.asarray(message.pose, dtype=np.float64),
        altitude=np.float64(message.altitude),
        grid=np.asarray(message.grid, dtype=np.float64),
        sender=np.uint32(message.sender),
        seq=np.uint64(message.seq),
        stamp_ns=np.uint64(message.stamp_ns),
        window=np.uint32(message.window),
    )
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


# --- inspect --------------------------------------------------------------------------------------


def describe_message(data: bytes, name: str) -> dict[str, Any]:
    """Header fields, tensor table and sizes of one message (checksum verified, nothing dequantised)."""
    from rsdfm import codec

    with codec.codec_errors_as_input_errors(name):
        message = codec.decode_header(data)
    tensors = [
        {"name": t_name, "dtype": dtype, "shape": list(shape), "payload_bytes": payload}
        for t_name, dtype, shape, payload in message.tensor_specs
    ]
    high = next((t for t in tensors if t["name"] == "high"), None)
    # The paper's baseline: the full fp32 BEV F [C, Y, X] with C = 2·C_high (high and low halves).
    full_bev_bytes = 2 * high["shape"][0] * high["shape"][1] * high["shape"][2] * 4 if high else None
    return {
        "kind": "message",
        "file": name,
        "version": message.version,
        "sender": message.sender,
        "seq": message.seq,
        "stamp_ns": message.stamp_ns,
        "pose": list(message.pose),
        "altitude": message.altitude,
        "grid": list(message.grid),
        "window": message.window,
        "compressed": message.compressed,
        "tensors": tensors,
        "wire_bytes": message.nbytes,
        "full_bev_fp32_bytes": full_bev_bytes,
        "ratio_to_fp32_full_bev": message.nbytes / full_bev_bytes if full_bev_bytes else None,
    }


def describe_recording(path: str, name: str) -> dict[str, Any]:
    """Channels, message counts, bytes per sender and time range of an MCAP recording."""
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
    info: dict[str, Any] = {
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
    # A collaboration session's recording also says what each link did (rsdfm.session knows the layout).
    from rsdfm.session.recording import SESSION_METADATA

    if SESSION_METADATA in metadata:
        from rsdfm.session.replay import describe_session

        info["session"] = describe_session(Path(path))
    return info


def _message_table(info: dict[str, Any]) -> str:
    lines = [f"message {info['file']}  (format v{info['version']}, {info['wire_bytes']} bytes on the wire)"]
    for key in ("sender", "seq", "stamp_ns", "pose", "altitude", "grid", "window", "compressed"):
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


def _recording_table(info: dict[str, Any]) -> str:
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
    session = info.get("session")
    if session is not None:
        lines.append(
            f"  session: {session['frames_recovered']} of {session['frames_configured']} frames recovered, "
            f"{session['quant']} on the wire (zstd {session['zstd_level']}), "
            f"checkpoint {session['checkpoint']}"
        )
        for sender, size in session["bytes_per_frame_by_sender"].items():
            lines.append(f"  UAV {sender:<4} sends {size:.0f} bytes/frame")
        for receiver, outcomes in session["link_outcomes_by_receiver"].items():
            counts = ", ".join(f"{count} {status}" for status, count in sorted(outcomes.items()))
            lines.append(f"  UAV {receiver:<4} received: {counts}")
    lines.extend(f"  metadata {key}: {values}" for key, values in info["metadata"].items())
    lines.extend(f"  warning: {warning}" for warning in info["warnings"])
    return "\n".join(lines)


def run_inspect(args: argparse.Namespace) -> int:
    from rsdfm import codec

    name = _name(args.input)
    if args.input == "-":
        data = read_input("-")
        if data.startswith(codec.MCAP_MAGIC):
            # RecordingReader opens a path, so a piped recording is spooled to a temporary file first.
            with tempfile.NamedTemporaryFile(suffix=".mcap") as spool:
                spool.write(data)
                spool.flush()
                info = describe_recording(spool.name, name)
        else:
            info = describe_message(data, name)
    else:
        try:
            with open(args.input, "rb") as file:
                head = file.read(len(codec.MCAP_MAGIC))
        except OSError as exc:
            raise InputError(f"cannot read {args.input}: {exc.strerror or exc}") from None
        if head == codec.MCAP_MAGIC:
            info = describe_recording(args.input, name)
        else:
            info = describe_message(read_input(args.input), name)
    if args.json:
        print(json.dumps(info, indent=2))
    else:
        print(_message_table(info) if info["kind"] == "message" else _recording_table(info))
    return 0
