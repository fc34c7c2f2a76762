"""Type stubs of ``rsdfm._codec``, the Rust extension built from ``crates/rsdfm-codec-py`` (kept by hand).

Wire format: ``crates/rsdfm-codec/wire-format.md`` (``docs/wire-format.md`` is the same file), versions 1
and 2: real tensors (f32, f16, int8; float32 arrays in and out), discrete ones (u8, u32, bits; uint8, uint32
and bool arrays in and out), empty ones, and sparse maps (``<map>.cells`` + ``<map>.values``). Heavy calls
(encode, decode, warp, recording I/O) release the GIL. Poses are SE(2) ``(x, y, yaw)`` of UAV ground frames
in the world; grids are ``(x_min, x_max, y_min, y_max, resolution)`` in metres; maps are ``[C, Y, X]``
(row ↔ y, column ↔ x).

Every argument is checked once, by the extension or by the crate. Each error kind of the crate
(``rsdfm_codec::CodecError``) raises its own class, every one a subclass of :class:`CodecError`:

- ``Truncated``, ``BadMagic``, ``UnsupportedVersion``, ``ChecksumMismatch``, ``LimitExceeded`` and
  ``InvalidMessage``: :class:`TruncatedError`, :class:`BadMagicError`, :class:`UnsupportedVersionError`,
  :class:`ChecksumError`, :class:`LimitExceededError` and :class:`InvalidMessageError`, from ``decode``,
  ``decode_header`` and ``Recorder.write`` (which verifies what it records);
- ``Encode``: :class:`EncodeError`, from ``encode`` (non-finite or unrepresentable values, shapes, names,
  an unknown quant, a zstd level outside 0..=``MAX_ZSTD_LEVEL``);
- ``InvalidArgument``: :class:`InvalidArgumentError`, also a ``ValueError``, from ``Header`` and
  ``Header.replace`` (the field it names), ``grid_shape``, ``warp``, ``warp_adjoint`` and
  :class:`WarpPlan` (also for an ``out=`` array of the wrong dtype or shape, not C-contiguous, read-only,
  or sharing memory with the input);
- ``Recording``: :class:`RecordingError`, from ``Recorder`` and ``RecordingReader``.

An argument of a type nothing converts (a dict for a :class:`Header`, a ``str`` for message bytes) raises
``TypeError``; an integer outside 64 bits for ``zstd_level``, or outside 32 unsigned bits for the
``sender`` of :func:`collab_topic`, raises ``OverflowError``.
"""

from collections.abc import Iterator, Mapping, Sequence
from os import PathLike
from types import TracebackType
from typing import Any, ClassVar, Final, Literal, Self, TypedDict, final, overload

import numpy as np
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
    "BadMagicError",
    "ChecksumError",
    "CodecError",
    "EncodeError",
    "Header",
    "InvalidArgumentError",
    "InvalidMessageError",
    "LimitExceededError",
    "Message",
    "Recorder",
    "RecordingError",
    "RecordingReader",
    "TruncatedError",
    "UnsupportedVersionError",
    "WarpPlan",
    "collab_topic",
    "decode",
    "decode_header",
    "encode",
    "grid_shape",
    "sender_of_topic",
    "sparse_cells_dtype",
    "warp",
    "warp_adjoint",
]

_Pose = tuple[float, float, float]
_Grid = tuple[float, float, float, float, float]
_Numbers = Sequence[float] | npt.NDArray[Any]  # any sequence of numbers, e.g. a tuple or a 1-D array
_Quant = Literal["f32", "f16", "int8"]
_Dtype = Literal["f32", "f16", "int8", "u8", "u32", "bits"]

#: The newest wire format version, which this build reads with every older one down to ``MIN_FORMAT_VERSION``;
#: a message is labelled with the lowest version whose rules it meets.
FORMAT_VERSION: Final[int]
#: The oldest wire format version this build reads.
MIN_FORMAT_VERSION: Final[int]
#: The first four bytes of every message, ``b"RSDF"``.
MAGIC: Final[bytes]
#: The MCAP ``message_encoding`` of recorded messages: the format's name and version.
MESSAGE_ENCODING: Final[str]
#: The schema of a recording's wire-message channels: its name, its encoding, and its data (the wire
#: format's spec, ``wire-format.md``, so that a recording describes its own bytes).
COLLAB_SCHEMA_NAME: Final[str]
COLLAB_SCHEMA_ENCODING: Final[str]
COLLAB_SCHEMA_DATA: Final[str]
#: Highest zstd level of a payload; ``zstd_level`` 0 leaves it raw.
MAX_ZSTD_LEVEL: Final[int]
#: Names of the real tensor encodings (``quant=``), in wire-code order: ``("f32", "f16", "int8")``.
QUANTS: Final[tuple[_Quant, ...]]
#: Names of every dtype, in wire-code order: ``QUANTS`` then ``("u8", "u32", "bits")``.
DTYPES: Final[tuple[_Dtype, ...]]
#: Suffix of a sparse map's cells entry, ``".cells"``.
CELLS_SUFFIX: Final[str]
#: Suffix of a sparse map's values entry, ``".values"``.
VALUES_SUFFIX: Final[str]
#: The first bytes of every MCAP file (MCAP spec, "Magic").
MCAP_MAGIC: Final[bytes]

class CodecError(Exception):
    """Base class of every codec error."""

class TruncatedError(CodecError):
    """The input ended before the message was complete."""

class BadMagicError(CodecError):
    """The input does not start with the message magic."""

class UnsupportedVersionError(CodecError):
    """A wire format version this build cannot read."""

class ChecksumError(CodecError):
    """The CRC-32 trailer does not match the message."""

class LimitExceededError(CodecError):
    """A length or count is over the decoder's limits."""

class InvalidMessageError(CodecError):
    """The message is structurally malformed."""

class EncodeError(CodecError):
    """``encode`` was given input it cannot represent (non-finite values, bad shapes, unknown quant)."""

class InvalidArgumentError(CodecError, ValueError):
    """A bad argument: a header field, pose, grid or map the crate cannot use (also a ValueError)."""

class RecordingError(CodecError):
    """MCAP I/O failed or a recording is malformed."""

class _HeaderFields(TypedDict):
    sender: int
    seq: int
    stamp_ns: int
    pose: _Pose
    altitude: float
    grid: _Grid
    window: int

@final
class Header:
    """The sender's metadata of one message (docs/design.md §6); frozen, and valid once made.

    ``sender`` is a u32 and ``seq``, ``stamp_ns`` (capture time, ns) are u64; ``pose`` is the sender's
    ground frame in the world, ``altitude`` its camera height above the ground in metres (both finite);
    ``grid`` is the BEV grid of the full-resolution maps in the sender's ground frame (finite, positive
    resolution, non-empty extent); ``window`` is the HLFDC window M ≥ 1 (``low`` is pooled by M).
    Anything else raises :class:`InvalidArgumentError` naming the field. Equal headers hash alike.
    """

    #: The field names in wire order, which are the constructor's keyword arguments.
    FIELDS: ClassVar[tuple[str, ...]]

    def __new__(
        cls,
        *,
        sender: int,
        seq: int,
        stamp_ns: int,
        pose: _Numbers,
        altitude: float,
        grid: _Numbers,
        window: int,
    ) -> Self: ...
    @property
    def sender(self) -> int: ...
    @property
    def seq(self) -> int: ...
    @property
    def stamp_ns(self) -> int: ...
    @property
    def pose(self) -> _Pose: ...
    @property
    def altitude(self) -> float: ...
    @property
    def grid(self) -> _Grid: ...
    @property
    def window(self) -> int: ...
    def as_dict(self) -> _HeaderFields:
        """``{field: value}`` in wire order; ``Header(**h.as_dict()) == h``."""
    def replace(
        self,
        *,
        sender: int = ...,
        seq: int = ...,
        stamp_ns: int = ...,
        pose: _Numbers = ...,
        altitude: float = ...,
        grid: _Numbers = ...,
        window: int = ...,
    ) -> Header:
        """A copy with the given fields changed, checked as the constructor checks."""
    def __eq__(self, value: object, /) -> bool: ...
    def __hash__(self) -> int: ...

@final
class Message:
    """A decoded message (``decode``) or a verified header (``decode_header``, whose ``tensors`` is empty)."""

    @property
    def header(self) -> Header: ...
    @property
    def tensors(self) -> dict[str, npt.NDArray[Any]]:
        """Tensors by name, in table order (a new dict each access): real ones dequantised to float32,
        u8 / u32 / bits ones as uint8 / uint32 / bool arrays."""
    @property
    def nbytes(self) -> int:
        """Size of the message on the wire."""
    @property
    def version(self) -> int: ...
    @property
    def compressed(self) -> bool:
        """Whether the payload was zstd-compressed."""
    @property
    def tensor_specs(self) -> list[tuple[str, _Dtype, tuple[int, ...], int]]:
        """``(name, dtype, shape, payload_bytes)`` per tensor; payload bytes are uncompressed."""
    @property
    def sparse_maps(self) -> list[tuple[str, int, int]]:
        """``(name, channels C, cells sent K)`` per sparse map, in table order of their values."""

def encode(
    tensors: Mapping[str, npt.ArrayLike],
    header: Header,
    *,
    quant: _Quant = "f32",
    zstd_level: int = 0,
) -> bytes:
    """Encodes named tensors of 1 to 4 dimensions and ``header`` into one message.

    bool, uint8 and uint32 numpy arrays are stored as bits, u8 and u32; every other array (any numbers)
    is cast to float32 and stored as ``quant`` (int8 per-channel affine over axis 0). Dimensions may be 0.
    Names ending in ``CELLS_SUFFIX`` / ``VALUES_SUFFIX`` are sparse maps and must pair up as the spec's
    §4.1 says. ``zstd_level`` 0 means no compression, 1..=``MAX_ZSTD_LEVEL`` a zstd level. Every problem
    is an :class:`EncodeError`.
    """

def decode(data: bytes | bytearray) -> Message:
    """Verifies and decodes a message; raises a ``CodecError`` subclass on bad input."""

def decode_header(data: bytes | bytearray) -> Message:
    """Verifies a message (structure, limits, checksum) without dequantising its tensors."""

def sparse_cells_dtype(grid_cells: int, count: int) -> Literal["bits", "u32"]:
    """The dtype the cells of a sparse map are sent as, ``count`` of ``grid_cells`` cells: ``"u32"`` (an
    index list, 4 bytes a cell) when it is smaller than the bitmap (``"bits"``, ``⌈grid_cells / 8⌉``)."""

def grid_shape(grid: _Numbers) -> tuple[int, int]:
    """``(Y, X)`` cells of a grid: its extents over its resolution, rounded (as ``BevGrid.shape``)."""

@overload
def warp(
    features: npt.NDArray[np.float64],
    src_pose: _Numbers,
    dst_pose: _Numbers,
    grid: _Numbers,
    *,
    out: npt.NDArray[np.float64] | None = None,
) -> npt.NDArray[np.float64]: ...
@overload
def warp(
    features: npt.ArrayLike,
    src_pose: _Numbers,
    dst_pose: _Numbers,
    grid: _Numbers,
    *,
    out: npt.NDArray[np.float32] | None = None,
) -> npt.NDArray[np.float32]:
    """``[C, Y, X]`` map of the sender (``src_pose``) resampled in the receiver's frame (``dst_pose``).

    Bilinear, cell-centre convention, zeros outside; ``features``' ``(Y, X)`` must match ``grid``.
    float64 maps are warped in float64, every other numeric map in float32. With ``out`` (an array of
    the result's dtype and shape, C-contiguous, writeable, sharing no memory with ``features``) the result
    is written there and ``out`` is returned; else a new array. Plans the warp on every call: a
    :class:`WarpPlan` plans it once for many maps.
    """

@overload
def warp_adjoint(
    grad: npt.NDArray[np.float64],
    src_pose: _Numbers,
    dst_pose: _Numbers,
    grid: _Numbers,
    *,
    out: npt.NDArray[np.float64] | None = None,
) -> npt.NDArray[np.float64]: ...
@overload
def warp_adjoint(
    grad: npt.ArrayLike,
    src_pose: _Numbers,
    dst_pose: _Numbers,
    grid: _Numbers,
    *,
    out: npt.NDArray[np.float32] | None = None,
) -> npt.NDArray[np.float32]:
    """The exact transpose of ``warp``: ``[C, Y, X]`` receiver-frame gradient → sender frame (``out`` as
    for ``warp``)."""

@final
class WarpPlan:
    """The warp of one (sender pose, receiver pose, grid), planned once: its sampling taps serve every map
    sent between that pair, forward and adjoint, in any number of calls (frozen; safe to share).

    ``WarpPlan(src, dst, grid).apply(x)`` equals ``warp(x, src, dst, grid)`` bit for bit, and
    ``apply_adjoint`` equals ``warp_adjoint``. The constructor checks the poses and the grid and builds
    the float32 taps; float64 taps are built on the first float64 map. Inputs and ``out`` are as for
    :func:`warp`; the maps' ``(Y, X)`` must be :attr:`shape`.
    """

    def __new__(cls, src_pose: _Numbers, dst_pose: _Numbers, grid: _Numbers) -> Self: ...
    @property
    def src_pose(self) -> _Pose: ...
    @property
    def dst_pose(self) -> _Pose: ...
    @property
    def grid(self) -> _Grid: ...
    @property
    def shape(self) -> tuple[int, int]:
        """``(Y, X)`` of the maps the plan warps: the grid's cells."""
    @overload
    def apply(
        self, maps: npt.NDArray[np.float64], *, out: npt.NDArray[np.float64] | None = None
    ) -> npt.NDArray[np.float64]: ...
    @overload
    def apply(
        self, maps: npt.ArrayLike, *, out: npt.NDArray[np.float32] | None = None
    ) -> npt.NDArray[np.float32]:
        """``[C, Y, X]`` maps in the sender's ground frame → the receiver's (into ``out`` if given)."""
    @overload
    def apply_adjoint(
        self, grad: npt.NDArray[np.float64], *, out: npt.NDArray[np.float64] | None = None
    ) -> npt.NDArray[np.float64]: ...
    @overload
    def apply_adjoint(
        self, grad: npt.ArrayLike, *, out: npt.NDArray[np.float32] | None = None
    ) -> npt.NDArray[np.float32]:
        """The exact transpose of :meth:`apply`: receiver-frame ``grad`` → sender frame."""

def collab_topic(sender: int) -> str:
    """The MCAP topic of a sender's collaboration messages, ``/uav/<sender>/collab`` (docs/design.md §7)."""

def sender_of_topic(topic: str) -> int | None:
    """The sender of a ``/uav/<id>/collab`` topic as :func:`collab_topic` writes it, None for any other."""

@final
class Recorder:
    """Writes a chunked, zstd-compressed MCAP recording; writes a metadata record ``name`` on creation."""

    def __new__(
        cls,
        path: str | PathLike[str],
        metadata: Mapping[str, str],
        *,
        name: str = "session",
        chunk_size: int = 1048576,
    ) -> Self: ...
    def write(self, data: bytes, log_time_ns: int, *, topic: str | None = None) -> None:
        """Records a wire message on ``topic`` (default ``/uav/<sender>/collab``); a bad message raises
        its decode error."""
    def write_json(
        self, topic: str, schema_name: str, schema_json: str, message_json: bytes, log_time_ns: int
    ) -> None:
        """Records a JSON message on ``topic`` whose ``jsonschema`` schema is ``schema_json``."""
    def add_metadata(self, name: str, values: Mapping[str, str]) -> None: ...
    def close(self) -> None:
        """Finishes the file (summary, footer); calling it again does nothing."""
    @property
    def closed(self) -> bool: ...
    def __enter__(self) -> Recorder: ...
    def __exit__(
        self,
        exc_type: type[BaseException] | None = None,
        exc: BaseException | None = None,
        traceback: TracebackType | None = None,
    ) -> bool: ...

@final
class RecordingReader:
    """Everything readable from an MCAP recording, read linearly (the summary section is not needed)."""

    def __new__(cls, path: str | PathLike[str]) -> Self: ...
    @property
    def metadata(self) -> dict[str, dict[str, str]]: ...
    @property
    def channels(self) -> list[dict[str, str | int]]:
        """``{"topic", "schema_name", "message_encoding", "count"}`` per channel."""
    @property
    def truncated(self) -> bool:
        """True when the file ended early; iteration still yields every complete chunk."""
    @property
    def warnings(self) -> list[str]: ...
    def __len__(self) -> int: ...
    def __iter__(self) -> Iterator[tuple[str, int, bytes]]:
        """``(topic, log_time_ns, data)`` in log-time order."""

# --- Signed envelopes (crates/rsdfm-codec/wire-format.md §11; crates/rsdfm-codec-py/src/auth.rs) ------
# The crate's ``Authentication`` error kind raises :class:`AuthenticationError`; a key or roster entry the
# crate cannot use raises :class:`InvalidArgumentError`; a damaged envelope the structural kinds above.

__all__ += [
    "AUTH_REASONS",
    "SESSION_LEN",
    "SIGNED_MAGIC",
    "SIGNED_VERSION",
    "AuthenticationError",
    "Roster",
    "Signed",
    "SigningKey",
    "Verifier",
    "envelope_fields",
    "open_signed",
    "sign_message",
    "sign_record",
]

#: The first four bytes of every signed envelope, ``b"RSDS"``.
SIGNED_MAGIC: Final[bytes]
#: The envelope version this build writes and reads.
SIGNED_VERSION: Final[int]
#: Bytes of a session (run) id; sixteen zero bytes are an envelope bound to no run.
SESSION_LEN: Final[int]
#: Every ``AuthenticationError.reason``, in the order of the checks.
AUTH_REASONS: Final[list[str]]

_Reason = Literal[
    "unsigned",
    "unknown_signer",
    "sender_mismatch",
    "wrong_channel",
    "wrong_session",
    "bad_signature",
    "replay",
    "stale",
]
_Content = Literal["message", "record"]

class AuthenticationError(CodecError):
    """A signed envelope was refused; ``reason`` names the check that failed (one of ``AUTH_REASONS``)."""

    reason: _Reason

@final
class SigningKey:
    """A sender's Ed25519 private key (``repr`` shows only the public key)."""

    @staticmethod
    def generate() -> SigningKey:
        """A fresh key from the operating system's CSPRNG."""
    @staticmethod
    def from_pem(pem: str) -> SigningKey:
        """Reads a PKCS#8 PEM private key (``InvalidArgumentError`` if it is none)."""
    def to_pem(self) -> str:
        """The key as PKCS#8 v1 PEM (the seed alone, as ``openssl genpkey -algorithm ed25519`` writes)."""
    @property
    def public_key(self) -> bytes:
        """The 32-byte public key."""

@final
class Roster:
    """The public keys a receiver trusts, by sender id; refuses non-points, weak keys and one key for two
    senders."""

    def __new__(cls, keys: Mapping[int, bytes]) -> Self: ...
    @property
    def senders(self) -> list[int]:
        """Sender ids in increasing order."""
    def public_key(self, sender: int) -> bytes | None: ...
    def __len__(self) -> int: ...
    def __contains__(self, sender: int, /) -> bool: ...

@final
class Signed:
    """A verified envelope."""

    @property
    def content(self) -> _Content: ...
    @property
    def channel(self) -> str:
        """The stream it was signed for, e.g. ``uav/3/collab``."""
    @property
    def signer(self) -> int: ...
    @property
    def seq(self) -> int: ...
    @property
    def stamp_ns(self) -> int: ...
    @property
    def nbytes(self) -> int:
        """Size of the whole envelope."""
    @property
    def session(self) -> bytes:
        """The 16-byte session (run id) it was signed for."""
    @property
    def body(self) -> bytes:
        """A complete, verified wire message (content ``"message"``) or the record's bytes."""

def sign_message(message: bytes, channel: str, key: SigningKey, *, session: bytes = ...) -> bytes:
    """The envelope of a wire message signed for ``channel`` of ``session`` (default: no run); signer, seq
    and stamp are its header's."""

def sign_record(
    body: bytes, *, channel: str, signer: int, seq: int, stamp_ns: int, key: SigningKey, session: bytes = ...
) -> bytes:
    """The envelope of opaque record bytes."""

def open_signed(
    data: bytes,
    roster: Roster,
    *,
    channel: str | None = None,
    sender: int | None = None,
    session: bytes | None = None,
    content: _Content | None = None,
    max_bytes: int = ...,
) -> Signed:
    """Verifies one envelope (no replay state); ``channel``/``sender``/``session``/``content``: what it must
    be signed for, by, in, and carry."""

class _EnvelopeFields(TypedDict):
    content: Literal["message", "record"]
    channel: str
    signer: int
    seq: int
    stamp_ns: int
    session: bytes
    body: bytes

def envelope_fields(data: bytes, *, max_bytes: int = ...) -> _EnvelopeFields:
    """The fields and body of an envelope as its bytes state them, its signature NOT verified (what a tool
    shows of an envelope it has no roster for): the crate checks its size, magic, version and layout as
    ``open_signed`` does (a wire message raises ``AuthenticationError`` with reason ``unsigned``, damage
    the structural kinds) and nothing else. Trust nothing in it; ``open_signed`` is what a receiver calls."""

@final
class Verifier:
    """A receiver's authentication state for one stream (of one session, when given): rejects other
    sessions, replays and stale stamps, per signer; its state moves only for an accepted envelope."""

    def __new__(
        cls, roster: Roster, *, window_ns: int, max_bytes: int = ..., session: bytes | None = None
    ) -> Self: ...
    def admit(
        self,
        data: bytes,
        now_ns: int | None = None,
        *,
        channel: str | None = None,
        sender: int | None = None,
        content: _Content | None = None,
    ) -> Signed:
        """``check``, then ``commit``."""
    def check(
        self,
        data: bytes,
        now_ns: int | None = None,
        *,
        channel: str | None = None,
        sender: int | None = None,
        content: _Content | None = None,
    ) -> Signed:
        """``open_signed`` (in this verifier's session), then requires seq and stamp newer than the signer's
        last and, with a clock ``now_ns``, the stamp within the window of it. Changes nothing."""
    def commit(self, signed: Signed) -> None:
        """Makes a checked envelope its signer's last (``replay`` if a newer one came in between)."""
    def last_accepted(self, signer: int) -> tuple[int, int] | None: ...
