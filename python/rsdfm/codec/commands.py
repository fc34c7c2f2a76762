"""`rsdfm encode` and `rsdfm decode`, and what `rsdfm inspect` reads: the wire format from the command line.

``rsdfm encode f.npz --quant int8 | rsdfm decode - -o g.npz`` round-trips maps through real message bytes.
``-`` is stdin/stdout; output files are written to a temporary file and renamed, so a failed run never
destroys an existing file. A corrupt or malformed input is one line on stderr and exit 3.

`rsdfm inspect` is registered by :mod:`rsdfm.session.commands`, the layer that knows both plain and
session recordings; it describes a message or a plain recording with :mod:`rsdfm.codec.describe`, which
never imports torch. Like the wire format, these commands know no tensor names.
"""

from __future__ import annotations

import argparse
import io
from pathlib import Path
from typing import TYPE_CHECKING, Any

from rsdfm.commandline import add_wire_options, read_input, write_binary_output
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
        description="Encode every array of an .npz (e.g. HLFDC's `high` [C, Y, X] and `low` "
        "[C, ⌈Y/M⌉, ⌈X/M⌉]; "
        "bool, uint8 and uint32 arrays as bits, u8 and u32, others in --quant) into one message; arrays "
        "named after a header field are the header: pose (3,), altitude, grid (5,), sender, seq, stamp_ns, "
        "window (an .npz without a [C, Y, X] map must give grid and window). Without a grid the maps are "
        f"centred on the sender at {DEFAULT_RESOLUTION} m per cell, sized to the largest map; without a "
        "window M is the largest map's rows over the smallest's; other fields default to 0.",
    )
    encode.add_argument("input", metavar="IN", help="input .npz, or - for stdin")
    encode.add_argument("-o", "--output", default="-", metavar="OUT", help="message file, or - for stdout")
    add_wire_options(encode)
    encode.add_argument(
        "--sign",
        type=Path,
        metavar="KEY",
        help="sign with the sender's private key (rsdfm keygen): write a signed envelope",
    )
    encode.set_defaults(handler=run_encode)

    decode = subparsers.add_parser(
        "decode",
        help="decode one wire message into an .npz",
        description="Verify and decode one message; the .npz holds its tensors and header keys.",
    )
    decode.add_argument("input", metavar="IN", help="message file, or - for stdin")
    decode.add_argument("-o", "--output", default="-", metavar="OUT.npz", help="output .npz, or - for stdout")
    decode.add_argument(
        "--verify",
        type=Path,
        metavar="ROSTER",
        help="IN is a signed envelope: verify it against this roster (rsdfm keygen) before decoding",
    )
    decode.add_argument(
        "--channel",
        metavar="CH",
        help="with --verify: the channel the envelope must be signed for, e.g. uav/3/collab "
        "(default: its signer's collaboration channel, what encode --sign writes)",
    )
    decode.set_defaults(handler=run_decode)


def _name(path: str) -> str:
    return "<stdin>" if path == "-" else path


# --- encode ---------------------------------------------------------------------------------------


def default_header_fields(maps: list[np.ndarray]) -> dict[str, Any]:
    """The header fields an .npz may leave out, from its ``[C, Y, X]`` maps (see `rsdfm encode --help`);
    without maps, every field but the grid and the window."""
    fields: dict[str, Any] = {"sender": 0, "seq": 0, "stamp_ns": 0, "pose": (0.0, 0.0, 0.0), "altitude": 0.0}
    if not maps:
        return fields
    by_cells = sorted(maps, key=lambda m: m.shape[1] * m.shape[2])
    rows, cols = by_cells[-1].shape[1:]
    half_x, half_y = cols * DEFAULT_RESOLUTION / 2, rows * DEFAULT_RESOLUTION / 2
    return fields | {
        "grid": (-half_x, half_x, -half_y, half_y, DEFAULT_RESOLUTION),
        "window": max(rows // by_cells[0].shape[1], 1),
    }


def load_message_npz(data: bytes, name: str) -> tuple[dict[str, np.ndarray], Header]:
    """``(tensors, header)`` from the bytes of an .npz in the form `rsdfm decode` writes.

    Arrays named after a :class:`~rsdfm.codec.Header` field are the header, every other array a tensor;
    the crate checks both (at :class:`~rsdfm.codec.Header` and at encode). InputError if it is not an .npz,
    holds neither a ``[C, Y, X]`` map nor a grid and a window, or a header field is invalid.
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
    given = {key: arrays[key].tolist() for key in codec.Header.FIELDS if key in arrays}
    if not maps and not {"grid", "window"} <= given.keys():
        raise InputError(
            f"{name}: no [C, Y, X] map to size the grid by, and no grid and window "
            f"(keys: {', '.join(sorted(arrays)) or 'none'})"
        )
    with codec.codec_errors_as_input_errors(name):
        header = codec.Header(**(default_header_fields(maps) | given))
    return tensors, header


def run_encode(args: argparse.Namespace) -> int:
    from rsdfm import codec

    name = _name(args.input)
    key = None if args.sign is None else codec.auth.load_signing_key(args.sign)
    tensors, header = load_message_npz(read_input(args.input), name)
    with codec.codec_errors_as_input_errors(name):
        data = codec.encode(tensors, header, quant=args.quant, zstd_level=args.zstd, signing_key=key)
    write_binary_output(args.output, data)
    return 0


# --- decode ---------------------------------------------------------------------------------------


def message_npz_bytes(message: Message) -> bytes:
    """The .npz form of a decoded message: its tensors and its header fields, as `rsdfm encode` reads."""
    import numpy as np

    arrays: dict[str, Any] = {
        **message.tensors,
        **{key: np.asarray(v) for key, v in message.header.as_dict().items()},
    }
    buffer = io.BytesIO()
    np.savez(buffer, **arrays)
    return buffer.getvalue()


def run_decode(args: argparse.Namespace) -> int:
    from rsdfm import codec

    name = _name(args.input)
    if args.channel is not None and args.verify is None:
        raise UsageError("--channel is what --verify checks: pass --verify ROSTER too")
    roster = None if args.verify is None else codec.auth.load_roster(args.verify)
    data = read_input(args.input)
    if roster is None and data.startswith(codec.auth.SIGNED_MAGIC):
        raise UsageError(f"{name} is a signed envelope: pass --verify ROSTER to check and decode it")
    with codec.codec_errors_as_input_errors(name):
        message = codec.decode(data, roster=roster, channel=args.channel)
    write_binary_output(args.output, message_npz_bytes(message))
    return 0
