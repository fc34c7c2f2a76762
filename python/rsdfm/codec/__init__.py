"""The message codec: every exchange between UAVs goes through the Rust crate `rsdfm-codec`.

This module re-exports the extension :mod:`rsdfm._codec` (typed in ``rsdfm/_codec.pyi``, which also lists
which error each bad input raises): the wire format and its :class:`Header`, the quantisers, the SE(2)
warp and the MCAP recorder are all the crate's, and the crate checks every argument (docs/design.md §5–§7,
``docs/wire-format.md``). What is added here is Python's side of reading a recording: warnings for a cut
or damaged file, and the CLI's view of a codec error.

Frames: a message carries maps ``[C, Y, X]`` in its *sender's* ground frame; :func:`warp` moves such a
map into a receiver's ground frame, and a :class:`WarpPlan` does so for every map sent between one pose
pair, planned once (both write into a caller's ``out=`` array when given one). Row r ↔ y =
y_min + (r + ½)·res, column c ↔ x = x_min + (c + ½)·res.
A message carries any named tensors (``docs/wire-format.md`` §3–§4): real ones (float32 in and out, stored
as ``quant``), uint8 / uint32 / bool arrays stored as they are (a JPEG's bytes, class labels, indices, masks),
empty ones (a box list of no boxes is ``[0, 9]``) and *sparse maps* (§4.1): a ``[C, Y, X]`` map on the
header's grid of which only some cells are sent, made by :func:`gather_cells` and read back by
:func:`scatter_cells` / :func:`cell_mask`.
The codec knows no tensor names beyond the sparse maps' suffixes: which maps a model sends, and on which
grid, is :mod:`rsdfm.models.exchange`'s. The torch glue (``warp_tensor``, ``transmit``) lives in
:mod:`rsdfm.codec.torch_ops` so that importing this module does not import torch.
Threads: the encoders, decoders and the warp run on rayon's global pool, ``RAYON_NUM_THREADS`` threads
(default: the CPU count), built by the first encode, decode or warp; with two threads or more the thread
that made that call works in the pool too, so its calls start at once (calls from other threads are
served by the pool's own threads).
"""

from __future__ import annotations

import contextlib
import os
import warnings
from collections.abc import Iterator, Mapping
from typing import TYPE_CHECKING, Literal

import numpy as np

from rsdfm import _codec
from rsdfm._codec import (
    CELLS_SUFFIX,
    COLLAB_SCHEMA_DATA,
    COLLAB_SCHEMA_ENCODING,
    COLLAB_SCHEMA_NAME,
    DTYPES,
    FORMAT_VERSION,
    MAGIC,
    MAX_ZSTD_LEVEL,
    MCAP_MAGIC,
    MESSAGE_ENCODING,
    MIN_FORMAT_VERSION,
    QUANTS,
    VALUES_SUFFIX,
    BadMagicError,
    ChecksumError,
    CodecError,
    EncodeError,
    Header,
    InvalidArgumentError,
    InvalidMessageError,
    LimitExceededError,
    Message,
    Recorder,
    RecordingError,
    RecordingReader,
    TruncatedError,
    UnsupportedVersionError,
    WarpPlan,
    collab_topic,
    decode_header,
    envelope_fields,
    grid_shape,
    sender_of_topic,
    sparse_cells_dtype,
    warp,
    warp_adjoint,
)
from rsdfm.codec import auth
from rsdfm.codec.auth import (
    AuthenticationError,
    Roster,
    Signed,
    SigningKey,
    Verifier,
    open_signed,
    sign_message,
    sign_record,
)
from rsdfm.errors import InputError

if TYPE_CHECKING:
    import numpy.typing as npt

__all__ = [
    "CELLS_SUFFIX",
    "COLLAB_SCHEMA_DATA",
    "COLLAB_SCHEMA_ENCODING",
    "COLLAB_SCHEMA_NAME",
    "DTYPES",
    "FORMAT_VERSION",
    "MAGIC",
    "MAX_ZSTD_LEVEL",
    "MCAP_MAGIC",
    "MESSAGE_ENCODING",
    "MIN_FORMAT_VERSION",
    "QUANTS",
    "VALUES_SUFFIX",
    # Signed envelopes (rsdfm.codec.auth)
    "AuthenticationError",
    "BadMagicError",
    "ChecksumError",
    "CodecError",
    "DamagedRecordingWarning",
    "EncodeError",
    "Header",
    "InvalidArgumentError",
    "InvalidMessageError",
    "LimitExceededError",
    "Message",
    "Recorder",
    "RecordingError",
    "RecordingReader",
    "Roster",
    "Signed",
    "SigningKey",
    "TruncatedError",
    "TruncatedRecordingWarning",
    "UnsupportedVersionError",
    "Verifier",
    "WarpPlan",
    "cell_mask",
    "codec_errors_as_input_errors",
    "collab_topic",
    "decode",
    "decode_header",
    "encode",
    "envelope_fields",
    "gather_cells",
    "grid_shape",
    "open_signed",
    "read_recording",
    "scatter_cells",
    "sender_of_topic",
    "sign_message",
    "sign_record",
    "sparse_cells_dtype",
    "warp",
    "warp_adjoint",
]


def encode(
    tensors: Mapping[str, npt.ArrayLike],
    header: Header,
    *,
    quant: Literal["f32", "f16", "int8"] = "f32",
    zstd_level: int = 0,
    signing_key: SigningKey | None = None,
) -> bytes:
    """:func:`rsdfm._codec.encode`: bool, uint8 and uint32 arrays are stored as bits, u8 and u32, every
    other array as float32 in ``quant``; with the sender's ``signing_key``, the message comes back in a
    signed envelope for the sender's ``uav/<sender>/collab`` channel (``docs/wire-format.md`` §11)."""
    message = _codec.encode(tensors, header, quant=quant, zstd_level=zstd_level)
    if signing_key is None:
        return message
    return sign_message(message, auth.channel(header.sender, "collab"), signing_key)


def decode(data: bytes | bytearray, roster: Roster | None = None, *, channel: str | None = None) -> Message:
    """:func:`rsdfm._codec.decode`; with a ``roster``, ``data`` must be a signed envelope of a wire message
    whose signature verifies with its sender's key in the roster, signed for ``channel`` (None: its
    signer's collaboration channel, ``uav/<signer>/collab``), checked before anything of the message is
    decoded (``AuthenticationError`` otherwise). Without one, a bare message (an envelope is a
    ``BadMagicError``)."""
    if roster is None:
        return _codec.decode(data)
    signed = open_signed(bytes(data), roster, channel=channel, content="message")
    if channel is None and signed.channel != auth.channel(signed.signer, "collab"):
        # Verified, but for another of its signer's streams: what the crate says of a channel it was told.
        open_signed(bytes(data), roster, channel=auth.channel(signed.signer, "collab"))
    return _codec.decode(signed.body)


def gather_cells(name: str, maps: npt.ArrayLike, mask: npt.ArrayLike) -> dict[str, np.ndarray]:
    """The sparse map ``name`` of ``maps`` at the cells where ``mask`` is true, as the tensors to encode
    (``docs/wire-format.md`` §4.1); merge them into :func:`encode`'s ``tensors``.

    ``maps`` is ``[C, Y, X]`` (any numbers, as float32) and ``mask`` ``[Y, X]`` (truthy = sent), both on
    the message header's grid in the sender's ground frame. Returns ``{name.cells: ..., name.values: [C, K]
    float32}``, the cells being whichever form the format prescribes for ``K`` of ``Y·X`` cells: the
    ``[Y, X]`` bool bitmap, or the ``[K]`` uint32 flat indices ``r·X + c`` (increasing) when 4 bytes a cell
    are fewer than the bitmap's ``⌈Y·X / 8⌉``. Values follow the cells in row-major order.

    Raises:
        InvalidArgumentError: ``maps`` is not 3-D, or ``mask`` is not ``[Y, X]`` of it.
    """
    maps = np.asarray(maps, dtype=np.float32)
    mask = np.asarray(mask, dtype=bool)
    if maps.ndim != 3 or mask.shape != maps.shape[1:]:
        raise InvalidArgumentError(
            f"sparse map '{name}': maps {maps.shape} and mask {mask.shape} are not [C, Y, X] and [Y, X]"
        )
    indices = np.flatnonzero(mask)
    values = maps.reshape(maps.shape[0], -1)[:, indices]
    cells = indices.astype(np.uint32) if sparse_cells_dtype(mask.size, indices.size) == "u32" else mask
    return {name + CELLS_SUFFIX: cells, name + VALUES_SUFFIX: values}


def cell_mask(message: Message, name: str) -> np.ndarray:
    """``[Y, X]`` bool: which cells of the header's grid the sparse map ``name`` of a decoded ``message``
    sends, whichever form they travelled in.

    Raises:
        InvalidArgumentError: the message has no sparse map ``name`` (or was only ``decode_header``-ed).
    """
    cells = _sparse_map_tensors(message, name)[0]
    if cells.dtype == np.bool_:
        return cells
    rows, cols = grid_shape(message.header.grid)
    mask = np.zeros(rows * cols, dtype=bool)
    mask[cells] = True
    return mask.reshape(rows, cols)


def scatter_cells(message: Message, name: str) -> np.ndarray:
    """The sparse map ``name`` of a decoded ``message`` as its dense ``[C, Y, X]`` float32 map on the
    header's grid (the sender's ground frame): the sent cells' values, zero at every other cell.

    Raises:
        InvalidArgumentError: the message has no sparse map ``name`` (or was only ``decode_header``-ed).
    """
    values = _sparse_map_tensors(message, name)[1]
    mask = cell_mask(message, name)
    dense = np.zeros((values.shape[0], *mask.shape), dtype=np.float32)
    dense.reshape(values.shape[0], -1)[:, np.flatnonzero(mask)] = values
    return dense


def _sparse_map_tensors(message: Message, name: str) -> tuple[np.ndarray, np.ndarray]:
    """``(cells, values)`` of the sparse map ``name`` of a decoded ``message`` (the decoder checked them)."""
    names = [sparse_map[0] for sparse_map in message.sparse_maps]
    tensors = message.tensors
    if name not in names or not tensors:
        raise InvalidArgumentError(
            f"the message has no decoded sparse map '{name}' (its sparse maps: {', '.join(names) or 'none'})"
        )
    return tensors[name + CELLS_SUFFIX], tensors[name + VALUES_SUFFIX]


class TruncatedRecordingWarning(UserWarning):
    """A recording ended mid-write; everything up to its last complete chunk was read."""


class DamagedRecordingWarning(UserWarning):
    """A complete recording had damaged chunks (or orphaned messages); every other message was read."""


def read_recording(path: str | os.PathLike[str]) -> Iterator[tuple[int, int, bytes]]:
    """``(sender, log_time_ns, message bytes)`` of every collaboration message, in log-time order.

    Other channels (Foxglove views) are skipped. A file cut off mid-write yields every message of its
    complete chunks and then warns with :class:`TruncatedRecordingWarning` instead of raising; a complete
    file with damaged chunks yields every other message and then warns with
    :class:`DamagedRecordingWarning`.

    Raises:
        RecordingError: the file is not an MCAP recording at all.
    """
    reader = RecordingReader(path)
    for topic, log_time_ns, data in reader:
        sender = sender_of_topic(topic)
        if sender is not None:
            yield sender, log_time_ns, data
    if reader.truncated:
        detail = "; ".join(reader.warnings) or "the file ended mid-write"
        warnings.warn(
            f"{os.fspath(path)}: truncated recording: {detail}", TruncatedRecordingWarning, stacklevel=2
        )
    elif reader.warnings:
        detail = "; ".join(reader.warnings)
        warnings.warn(
            f"{os.fspath(path)}: damaged recording: {detail}", DamagedRecordingWarning, stacklevel=2
        )


@contextlib.contextmanager
def codec_errors_as_input_errors(what: str) -> Iterator[None]:
    """Re-raise a CodecError as the CLI's InputError (exit 3), prefixed with what was being read."""
    try:
        yield
    except CodecError as exc:
        raise InputError(f"{what}: {exc}") from exc
