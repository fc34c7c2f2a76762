"""The message codec: every exchange between UAVs goes through the Rust crate `rsdfm-codec`.

This module re-exports the extension :mod:`rsdfm._codec` (typed in ``rsdfm/_codec.pyi``, which also lists
which error each bad input raises): the wire format and its :class:`Header`, the quantisers, the SE(2)
warp and the MCAP recorder are all the crate's, and the crate checks every argument (DESIGN.md §5–§7,
``docs/wire-format.md``). What is added here is Python's side of reading a recording: warnings for a cut
or damaged file, and the CLI's view of a codec error.

Frames: a message carries maps ``[C, Y, X]`` in its *sender's* ground frame; :func:`warp` moves such a
map into a receiver's ground frame, and a :class:`WarpPlan` does so for every map sent between one pose
pair, planned once (both write into a caller's ``out=`` array when given one). Row r ↔ y =
y_min + (r + ½)·res, column c ↔ x = x_min + (c + ½)·res.
The codec knows no tensor names: which maps a model sends, and on which grid, is
:mod:`rsdfm.models.exchange`'s. The torch glue (``warp_tensor``, ``transmit``) lives in
:mod:`rsdfm.codec.torch_ops` so that importing this module does not import torch.
"""

from __future__ import annotations

import contextlib
import os
import warnings
from collections.abc import Iterator, Mapping
from typing import TYPE_CHECKING, Literal

from rsdfm import _codec
from rsdfm._codec import (
    FORMAT_VERSION,
    MAGIC,
    MAX_ZSTD_LEVEL,
    MCAP_MAGIC,
    MESSAGE_ENCODING,
    QUANTS,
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
    grid_shape,
    sender_of_topic,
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
    "FORMAT_VERSION",
    "MAGIC",
    "MAX_ZSTD_LEVEL",
    "MCAP_MAGIC",
    "MESSAGE_ENCODING",
    "QUANTS",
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
    "codec_errors_as_input_errors",
    "collab_topic",
    "decode",
    "decode_header",
    "encode",
    "grid_shape",
    "open_signed",
    "read_recording",
    "sender_of_topic",
    "sign_message",
    "sign_record",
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
    """:func:`rsdfm._codec.encode`; with the sender's ``signing_key``, the message comes back in a signed
    envelope for the sender's ``uav/<sender>/collab`` channel (``docs/wire-format.md`` §11)."""
    message = _codec.encode(tensors, header, quant=quant, zstd_level=zstd_level)
    if signing_key is None:
        return message
    return sign_message(message, auth.channel(header.sender, "collab"), signing_key)


def decode(data: bytes | bytearray, roster: Roster | None = None) -> Message:
    """:func:`rsdfm._codec.decode`; with a ``roster``, ``data`` must be a signed envelope whose signature
    verifies with its sender's key in the roster, checked before anything of the message is decoded
    (``AuthenticationError`` otherwise). Without one, a bare message (an envelope is a ``BadMagicError``)."""
    if roster is None:
        return _codec.decode(data)
    signed = open_signed(bytes(data), roster)
    if signed.content != "message":
        raise InvalidMessageError(f"the envelope carries a {signed.content}, not a wire message")
    return _codec.decode(signed.body)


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
