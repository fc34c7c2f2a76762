"""Type stubs of ``rsdfm._codec``, the Rust extension built from ``crates/rsdfm-codec-py`` (kept by hand).

Wire format: ``docs/wire-format.md``. Heavy calls (encode, decode, warp, recording I/O) release the GIL.
Poses are SE(2) ``(x, y, yaw)`` of UAV ground frames in the world; grids are
``(x_min, x_max, y_min, y_max, resolution)`` in metres; maps are ``[C, Y, X]`` (row ↔ y, column ↔ x).
"""

from collections.abc import Iterator
from os import PathLike
from types import TracebackType
from typing import Literal, TypeVar

import numpy as np
import numpy.typing as npt

_Float = TypeVar("_Float", np.float32, np.float64)
Pose = tuple[float, float, float]
Grid = tuple[float, float, float, float, float]

FORMAT_VERSION: int
MAGIC: bytes
MESSAGE_ENCODING: str

class CodecError(Exception):
    """Base class of every codec error (also raised for invalid warp arguments)."""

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

class RecordingError(CodecError):
    """MCAP I/O failed or a recording is malformed."""

class Message:
    """A decoded message (``decode``) or a verified header (``decode_header``, whose ``tensors`` is empty)."""

    @property
    def tensors(self) -> dict[str, npt.NDArray[np.float32]]:
        """Dequantised tensors by name, in table order (a new dict each access)."""
    @property
    def sender(self) -> int: ...
    @property
    def seq(self) -> int: ...
    @property
    def stamp_ns(self) -> int: ...
    @property
    def pose(self) -> Pose:
        """The sender's ground-frame pose in the world."""
    @property
    def altitude(self) -> float: ...
    @property
    def grid(self) -> Grid:
        """The BEV grid of the full-resolution tensors, in the sender's ground frame."""
    @property
    def window(self) -> int:
        """HLFDC window M."""
    @property
    def nbytes(self) -> int:
        """Size of the message on the wire."""
    @property
    def version(self) -> int: ...
    @property
    def compressed(self) -> bool:
        """Whether the payload was zstd-compressed."""
    @property
    def tensor_specs(self) -> list[tuple[str, Literal["f32", "f16", "int8"], tuple[int, ...], int]]:
        """``(name, dtype, shape, payload_bytes)`` per tensor; payload bytes are uncompressed."""

def encode(
    tensors: dict[str, npt.NDArray[np.float32]],
    *,
    sender: int,
    seq: int,
    stamp_ns: int,
    pose: Pose,
    altitude: float,
    grid: Grid,
    window: int,
    quant: Literal["f32", "f16", "int8"] = "f32",
    zstd_level: int = 0,
) -> bytes:
    """Encodes float32 ``[C, Y, X]`` tensors into one message.

    int8 is per-channel affine over axis 0; ``zstd_level`` 0 means no compression, 1..=22 a zstd level.
    """

def decode(data: bytes) -> Message:
    """Verifies and decodes a message; raises a ``CodecError`` subclass on bad input."""

def decode_header(data: bytes) -> Message:
    """Verifies a message (structure, limits, checksum) without dequantising its tensors."""

def warp(features: npt.NDArray[_Float], src_pose: Pose, dst_pose: Pose, grid: Grid) -> npt.NDArray[_Float]:
    """``[C, Y, X]`` map of the sender (``src_pose``) resampled in the receiver's frame (``dst_pose``).

    Bilinear, cell-centre convention, zeros outside; ``features``' ``(Y, X)`` must match ``grid``.
    """

def warp_adjoint(
    grad: npt.NDArray[_Float], src_pose: Pose, dst_pose: Pose, grid: Grid
) -> npt.NDArray[_Float]:
    """The exact transpose of ``warp``: ``[C, Y, X]`` receiver-frame gradient → sender frame."""

class Recorder:
    """Writes a chunked, zstd-compressed MCAP recording; writes a metadata record ``name`` on creation."""

    def __init__(
        self,
        path: str | PathLike[str],
        metadata: dict[str, str],
        *,
        name: str = "session",
        chunk_size: int = 1048576,
    ) -> None: ...
    def write(self, data: bytes, log_time_ns: int, *, topic: str | None = None) -> None:
        """Records a wire message on ``topic`` (default ``/uav/<sender>/collab``); a bad message raises
        its decode error."""
    def write_json(
        self, topic: str, schema_name: str, schema_json: str, message_json: bytes, log_time_ns: int
    ) -> None:
        """Records a JSON message on ``topic`` whose ``jsonschema`` schema is ``schema_json``."""
    def add_metadata(self, name: str, values: dict[str, str]) -> None: ...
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

class RecordingReader:
    """Everything readable from an MCAP recording, read linearly (the summary section is not needed)."""

    def __init__(self, path: str | PathLike[str]) -> None: ...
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
