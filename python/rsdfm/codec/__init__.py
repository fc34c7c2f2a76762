"""The message codec: every exchange between UAVs goes through the Rust crate `rsdfm-codec`.

This module is a thin typed layer over the extension :mod:`rsdfm._codec`. It checks arguments in Python
(so that a wrong-length pose or a 2-D map fails with a message that names the argument), casts arrays to
the C-contiguous float32 the crate takes, and otherwise hands straight through: the wire format, the
quantisers, the SE(2) warp and the MCAP recorder are all the crate's (DESIGN.md §5–§7,
``docs/wire-format.md``).

Frames: a message carries maps ``[C, Y, X]`` in its *sender's* ground frame; :func:`warp` moves such a
map into a receiver's ground frame. Row r ↔ y = y_min + (r + ½)·res, column c ↔ x = x_min + (c + ½)·res.
The torch glue used by the model (``warp_tensor``, ``transmit``) lives in :mod:`rsdfm.codec.torch_ops`
so that importing this module does not import torch.
"""

from __future__ import annotations

import contextlib
import math
import operator
import os
import re
import warnings
from collections.abc import Iterator, Mapping, Sequence
from typing import Any

import numpy as np

from rsdfm import _codec
from rsdfm._codec import (
    FORMAT_VERSION,
    MAGIC,
    MESSAGE_ENCODING,
    BadMagicError,
    ChecksumError,
    CodecError,
    EncodeError,
    InvalidMessageError,
    LimitExceededError,
    Message,
    Recorder,
    RecordingError,
    RecordingReader,
    TruncatedError,
    UnsupportedVersionError,
)
from rsdfm.errors import InputError
from rsdfm.geometry import BevGrid

__all__ = [
    "FORMAT_VERSION",
    "MAGIC",
    "MAX_ZSTD_LEVEL",
    "MCAP_MAGIC",
    "MESSAGE_ENCODING",
    "QUANTS",
    "BadMagicError",
    "ChecksumError",
    "CodecError",
    "DamagedRecordingWarning",
    "EncodeError",
    "InvalidMessageError",
    "LimitExceededError",
    "Message",
    "Recorder",
    "RecordingError",
    "RecordingReader",
    "TruncatedError",
    "TruncatedRecordingWarning",
    "UnsupportedVersionError",
    "check_bev_message",
    "codec_errors_as_input_errors",
    "collab_topic",
    "decode",
    "decode_header",
    "encode",
    "grid_shape",
    "read_recording",
    "sender_of_topic",
    "warp",
    "warp_adjoint",
]

#: Tensor encodings the wire format knows (``docs/wire-format.md``).
QUANTS = ("f32", "f16", "int8")
#: The first bytes of every MCAP file (MCAP spec, "Magic").
MCAP_MAGIC = b"\x89MCAP0\r\n"
#: zstd levels of the payload: 0 leaves it raw, 1..=22 compress (docs/wire-format.md).
MAX_ZSTD_LEVEL = 22
#: Message tensors on the full-resolution grid; ``low`` lives on that grid pooled by the window M.
_FULL_GRID_TENSORS = ("high", "full", "bev")
_COARSE_GRID_TENSORS = ("low",)

Pose = tuple[float, float, float]
Grid = tuple[float, float, float, float, float]
_COLLAB_TOPIC = re.compile(r"^/uav/(\d+)/collab$")


class TruncatedRecordingWarning(UserWarning):
    """A recording ended mid-write; everything up to its last complete chunk was read."""


class DamagedRecordingWarning(UserWarning):
    """A complete recording had damaged chunks (or orphaned messages); every other message was read."""


# --- argument checks ------------------------------------------------------------------------------


def _floats(name: str, value: Any, length: int) -> tuple[float, ...]:
    """``value`` as a tuple of ``length`` finite floats, or a ValueError naming ``name``."""
    try:
        items = tuple(float(v) for v in np.asarray(value, dtype=np.float64).reshape(-1))
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be {length} numbers, got {value!r}") from exc
    if len(items) != length or np.ndim(value) > 1:
        raise ValueError(f"{name} must be {length} numbers, got {len(items)}")
    if not all(math.isfinite(v) for v in items):
        raise ValueError(f"{name} must be finite, got {items}")
    return items


def _pose(name: str, value: Any) -> Pose:
    x, y, yaw = _floats(name, value, 3)
    return x, y, yaw


def _grid(value: Any) -> Grid:
    """A grid ``(x_min, x_max, y_min, y_max, resolution)`` with positive extent and resolution."""
    x_min, x_max, y_min, y_max, resolution = _floats("grid", value, 5)
    if not (resolution > 0 and x_max > x_min and y_max > y_min):
        raise ValueError(
            f"grid must be (x_min, x_max, y_min, y_max, resolution) with x_max > x_min, y_max > y_min "
            f"and resolution > 0, got {(x_min, x_max, y_min, y_max, resolution)}"
        )
    return x_min, x_max, y_min, y_max, resolution


def grid_shape(grid: Any) -> tuple[int, int]:
    """``(Y, X)`` cells of a grid tuple ``(x_min, x_max, y_min, y_max, resolution)``."""
    return BevGrid(*_grid(grid)).shape


def _uint(name: str, value: Any, bits: int) -> int:
    try:
        number = operator.index(value)
    except TypeError as exc:
        raise ValueError(f"{name} must be an integer, got {value!r}") from exc
    if not 0 <= number < 1 << bits:
        raise ValueError(f"{name} must be in [0, 2^{bits}), got {number}")
    return number


def _zstd_level(value: Any) -> int:
    try:
        level = operator.index(value)
    except TypeError as exc:
        raise ValueError(f"zstd_level must be an integer, got {value!r}") from exc
    if not 0 <= level <= MAX_ZSTD_LEVEL:
        raise ValueError(f"zstd_level must be 0 (off) or a level in 1..{MAX_ZSTD_LEVEL}, got {level}")
    return level


def _map(name: str, array: Any, float64_ok: bool = False) -> np.ndarray:
    """A ``[C, Y, X]`` array as C-contiguous float32 (or float64 where the crate takes it)."""
    array = np.asarray(array)
    if array.ndim != 3:
        raise ValueError(f"{name} must be a 3-D [C, Y, X] array, got shape {array.shape}")
    dtype = np.float64 if float64_ok and array.dtype == np.float64 else np.float32
    return np.ascontiguousarray(array, dtype=dtype)


def _check_on_grid(name: str, array: np.ndarray, grid: Grid) -> None:
    if array.shape[1:] != grid_shape(grid):
        raise ValueError(
            f"{name} is {array.shape[1]}×{array.shape[2]} cells but grid {grid} is "
            f"{'×'.join(map(str, grid_shape(grid)))}"
        )


def _bytes(data: Any) -> bytes:
    if isinstance(data, bytes):
        return data
    if isinstance(data, bytearray | memoryview):
        return bytes(data)
    raise TypeError(f"a message must be bytes, got {type(data).__name__}")


# --- messages -------------------------------------------------------------------------------------


def encode(
    tensors: Mapping[str, Any],
    *,
    sender: int,
    seq: int,
    stamp_ns: int,
    pose: Sequence[float],
    altitude: float,
    grid: Sequence[float],
    window: int,
    quant: str = "f32",
    zstd_level: int = 0,
) -> bytes:
    """Encode one UAV's message for one frame (DESIGN.md §6).

    Args:
        tensors: named maps ``[C_k, Y_k, X_k]`` in the sender's ground frame; the model sends ``high``
            ``[C/2, Y, X]`` and ``low`` ``[C/2, Y/M, X/M]``. Cast to C-contiguous float32.
        sender: UAV id (u32). seq: frame sequence number (u64). stamp_ns: capture time in ns (u64).
        pose: sender ground-frame pose ``(x, y, yaw)`` in the world, metres and radians.
        altitude: camera height above the ground, metres.
        grid: ``(x_min, x_max, y_min, y_max, resolution)`` of the full-resolution maps, metres.
        window: HLFDC window M (``low`` is ``high`` average-pooled by M).
        quant: ``"f32"`` (lossless), ``"f16"`` (IEEE half) or ``"int8"`` (per-channel affine).
        zstd_level: 0 for no compression, else the zstd level (1..22) applied to the payload.

    Raises:
        EncodeError: non-finite values, a tensor that is not 3-D, an unknown quantiser, a bad header field
            or zstd level.
    """
    try:
        if not isinstance(tensors, Mapping) or not tensors:
            raise ValueError("tensors must be a non-empty mapping of name to [C, Y, X] array")
        arrays = {str(name): _map(f"tensor {name!r}", array) for name, array in tensors.items()}
        if quant not in QUANTS:
            raise ValueError(f"unknown quant {quant!r}; expected one of {', '.join(QUANTS)}")
        header = dict(
            sender=_uint("sender", sender, 32),
            seq=_uint("seq", seq, 64),
            stamp_ns=_uint("stamp_ns", stamp_ns, 64),
            pose=_pose("pose", pose),
            altitude=_floats("altitude", altitude, 1)[0],
            grid=_grid(grid),
            window=_uint("window", window, 32),
            quant=quant,
            zstd_level=_zstd_level(zstd_level),
        )
    except (TypeError, ValueError) as exc:
        raise EncodeError(str(exc)) from None
    return _codec.encode(arrays, **header)


def decode(data: bytes | bytearray | memoryview) -> Message:
    """Verify and decode one message; ``.tensors`` are float32 ``[C, Y, X]`` in the sender's frame.

    The check is structural (what the wire format says); whether the tensors fit the header's grid is
    :func:`check_bev_message`'s, which a receiver calls before warping them.

    Raises:
        CodecError: the subclass says why (truncated, bad magic, unsupported version, checksum, limits).
    """
    return _codec.decode(_bytes(data))


def decode_header(data: bytes | bytearray | memoryview) -> Message:
    """Verify a message's checksum and read its header and tensor table without dequantising.

    The result has every field of :func:`decode`'s except ``.tensors``, which is empty.
    """
    return _codec.decode_header(_bytes(data))


def check_bev_message(message: Message) -> None:
    """Check that a decoded message's maps lie on its header's grid, as a receiver needs to warp them.

    ``high``, ``full`` and ``bev`` must be ``[C, Y, X]`` with ``(Y, X) = grid_shape(message.grid)``;
    ``low`` must be ``[C, Y // M, X // M]`` with M = ``message.window``. Works on :func:`decode` and
    :func:`decode_header` results alike (it reads ``tensor_specs``). :func:`decode` does not call it:
    the wire format itself allows any named tensors.

    Raises:
        InvalidMessageError: a tensor of another name, another rank or another spatial shape.
    """
    rows, cols = grid_shape(message.grid)  # decode has checked the grid and that the window is ≥ 1
    window = message.window
    for name, _, shape, _ in message.tensor_specs:
        if name in _FULL_GRID_TENSORS:
            cells, where = (rows, cols), f"grid {message.grid}"
        elif name in _COARSE_GRID_TENSORS:
            cells, where = (rows // window, cols // window), f"grid {message.grid} pooled by {window}"
        else:
            known = ", ".join(repr(n) for n in _FULL_GRID_TENSORS + _COARSE_GRID_TENSORS)
            raise InvalidMessageError(f"tensor {name!r} is not a BEV map (expected {known})")
        if len(shape) != 3 or tuple(shape[1:]) != cells:
            raise InvalidMessageError(
                f"tensor {name!r} has shape {list(shape)}, expected [C, {cells[0]}, {cells[1]}] on {where}"
            )


# --- SE(2) warp -----------------------------------------------------------------------------------


def warp(
    features: Any, src_pose: Sequence[float], dst_pose: Sequence[float], grid: Sequence[float]
) -> np.ndarray:
    """Move ``features`` ``[C, Y, X]`` from the sender's ground frame into the receiver's (DESIGN.md §5).

    For each receiver cell centre p the sender map is sampled bilinearly at T_src→dst⁻¹ p, zeros outside;
    both maps lie on the same ``grid`` in their own frames.

    Args:
        features: ``[C, Y, X]`` on ``grid`` in the frame of ``src_pose``; float64 stays float64,
            everything else is computed in float32.
        src_pose, dst_pose: ``(x, y, yaw)`` of the sender's and the receiver's ground frames in the world.
        grid: ``(x_min, x_max, y_min, y_max, resolution)``.

    Returns:
        ``[C, Y, X]`` in the frame of ``dst_pose``, the dtype of the computation.
    """
    features = _map("features", features, float64_ok=True)
    grid = _grid(grid)
    _check_on_grid("features", features, grid)
    return _codec.warp(features, _pose("src_pose", src_pose), _pose("dst_pose", dst_pose), grid)


def warp_adjoint(
    grad: Any, src_pose: Sequence[float], dst_pose: Sequence[float], grid: Sequence[float]
) -> np.ndarray:
    """The exact transpose of :func:`warp` for the same poses: ``[C, Y, X]`` receiver → sender frame.

    ⟨warp(x), y⟩ = ⟨x, warp_adjoint(y)⟩ for every x, y; the model's backward pass uses it.
    """
    grad = _map("grad", grad, float64_ok=True)
    grid = _grid(grid)
    _check_on_grid("grad", grad, grid)
    return _codec.warp_adjoint(grad, _pose("src_pose", src_pose), _pose("dst_pose", dst_pose), grid)


# --- recordings -----------------------------------------------------------------------------------


def collab_topic(sender: int) -> str:
    """The MCAP channel of a sender's raw messages (DESIGN.md §7)."""
    return f"/uav/{sender}/collab"


def sender_of_topic(topic: str) -> int | None:
    """The sender id of a ``/uav/<id>/collab`` topic, None for any other channel."""
    match = _COLLAB_TOPIC.match(topic)
    return int(match.group(1)) if match else None


def read_recording(path: str | os.PathLike[str]) -> Iterator[tuple[int, int, bytes]]:
    """``(sender, log_time_ns, message bytes)`` of every collaboration message, in log-time order.

    Other channels (Foxglove views) are skipped. A file cut off mid-write yields every message of its
    complete chunks and then warns with :class:`TruncatedRecordingWarning` instead of raising; a complete
    file with damaged chunks yields every other message and then warns with
    :class:`DamagedRecordingWarning`.

    Raises:
        RecordingError: the file is not an MCAP recording at all.
    """
    reader = RecordingReader(os.fspath(path))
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
