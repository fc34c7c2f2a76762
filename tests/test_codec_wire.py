"""Hostile bytes: every truncation, random byte flips, bad magic, unknown version, absurd sizes, and
well-formed messages whose maps do not fit their grid (the receiver's check, in rsdfm.models.exchange).

A decoder must answer each with the right CodecError subclass, never a crash or a huge allocation.
The header offsets used here are those of docs/wire-format.md (version 1).
"""

from __future__ import annotations

import struct
import zlib

import numpy as np
import pytest

from rsdfm import codec
from rsdfm.models.message import check_bev_message

VERSION_OFFSET = 4
HEADER_LEN = 124
PAYLOAD_LEN_OFFSET = 116  # stored payload length (u64), the last header field


def with_crc(body: bytes) -> bytes:
    """``body`` (a message without its trailer) with a correct CRC-32 appended."""
    return body + struct.pack("<I", zlib.crc32(body))


@pytest.mark.parametrize(("quant", "zstd_level"), [("f32", 0), ("f16", 0), ("int8", 0), ("int8", 3)])
def test_every_truncation_is_a_truncated_error(make_message, quant: str, zstd_level: int) -> None:
    data, _, _ = make_message(quant=quant, zstd_level=zstd_level)
    for length in range(len(data)):
        with pytest.raises(codec.TruncatedError):
            codec.decode(data[:length])
        with pytest.raises(codec.TruncatedError):
            codec.decode_header(data[:length])


@pytest.mark.parametrize(("quant", "zstd_level"), [("f32", 0), ("int8", 3)])
def test_random_byte_flips_raise_a_specific_codec_error(make_message, quant: str, zstd_level: int) -> None:
    data, _, _ = make_message(quant=quant, zstd_level=zstd_level)
    rng = np.random.default_rng(7)
    positions = rng.integers(0, len(data), size=5000)
    masks = rng.integers(1, 256, size=5000)
    kinds: set[type] = set()
    for position, mask in zip(positions, masks, strict=True):
        corrupt = bytearray(data)
        corrupt[position] ^= int(mask)
        # CRC-32 catches every single-byte error, so no flip may decode.
        with pytest.raises(codec.CodecError) as caught:
            codec.decode(bytes(corrupt))
        kinds.add(type(caught.value))
    assert codec.CodecError not in kinds
    assert codec.ChecksumError in kinds


def test_wrong_magic_and_trailing_bytes(make_message) -> None:
    data, _, _ = make_message()
    with pytest.raises(codec.BadMagicError, match=r'^bad magic: expected "RSDF", found "XSDF"$'):
        codec.decode(b"XSDF" + data[4:])
    # Bytes outside printable ASCII are escaped, as in a bytes literal: the text stays one line.
    with pytest.raises(codec.BadMagicError, match=r'found "\\x89MCA"$'):
        codec.decode(b"\x89MCAP0\r\n" + data)
    with pytest.raises(codec.BadMagicError, match=r'found "vm\\n"$'):
        codec.decode(b"vm\n")
    with pytest.raises(codec.InvalidMessageError):
        codec.decode(data + b"\0")


def test_unknown_version_is_unsupported(make_message) -> None:
    data, _, _ = make_message()
    body = bytearray(data[:-4])
    struct.pack_into("<H", body, VERSION_OFFSET, codec.FORMAT_VERSION + 1)
    with pytest.raises(codec.UnsupportedVersionError, match=str(codec.FORMAT_VERSION + 1)):
        codec.decode(with_crc(bytes(body)))


def test_checksum_mismatch(make_message) -> None:
    data, _, _ = make_message()
    corrupt = bytearray(data)
    corrupt[-1] ^= 0xFF
    with pytest.raises(codec.ChecksumError):
        codec.decode(bytes(corrupt))
    corrupt = bytearray(data)
    corrupt[-10] ^= 0x01  # inside the payload, which only the CRC covers
    with pytest.raises(codec.ChecksumError):
        codec.decode_header(bytes(corrupt))


def test_absurd_sizes_hit_the_limits_before_any_allocation(make_message) -> None:
    data, _, _ = make_message()
    body = bytearray(data[:-4])
    # The first tensor's first dimension (table: name length, "high", dtype, ndim, dims...).
    first_dim = HEADER_LEN + 1 + len("high") + 2
    struct.pack_into("<I", body, first_dim, 0xFFFF_FFFF)
    with pytest.raises(codec.LimitExceededError):
        codec.decode(with_crc(bytes(body)))

    body = bytearray(data[:-4])
    struct.pack_into("<Q", body, PAYLOAD_LEN_OFFSET, 1 << 62)
    with pytest.raises(codec.LimitExceededError):
        codec.decode(with_crc(bytes(body)))


def test_check_bev_message_accepts_maps_on_the_grid(make_message, bev_tensors, message_header) -> None:
    data, _, _ = make_message(quant="int8")
    check_bev_message(codec.decode(data))
    check_bev_message(codec.decode_header(data))
    for name in ("full", "bev"):
        check_bev_message(codec.decode(codec.encode({name: bev_tensors["high"]}, message_header)))


@pytest.mark.parametrize(
    ("change", "match"),
    [
        (
            {"grid": (-12.0, 12.0, -6.0, 13.5, 0.75)},
            r"'high' has shape \[4, 24, 32\], expected \[C, 26, 32\]",
        ),
        ({"grid": (-12.0, 12.75, -6.0, 12.0, 0.75)}, r"'high' .* expected \[C, 24, 33\]"),
        ({"window": 2}, r"'low' has shape \[4, 6, 8\], expected \[C, 12, 16\]"),
        ({"window": 64}, r"'low' has shape \[4, 6, 8\], expected \[C, 1, 1\]"),  # ⌈24/64⌉ × ⌈32/64⌉
        ({"extra": np.zeros((1, 24, 32), np.float32)}, "'extra' is not a BEV map"),
        ({"full": np.zeros((2, 32, 24), np.float32)}, r"'full' .* expected \[C, 24, 32\]"),
    ],
)
def test_check_bev_message_rejects_maps_off_the_grid(bev_tensors, message_header, change, match) -> None:
    tensors = {**bev_tensors, **{k: v for k, v in change.items() if isinstance(v, np.ndarray)}}
    header = message_header.replace(**{k: v for k, v in change.items() if not isinstance(v, np.ndarray)})
    message = codec.decode(codec.encode(tensors, header))  # structurally valid: decode accepts it
    with pytest.raises(codec.InvalidMessageError, match=match):
        check_bev_message(message)
