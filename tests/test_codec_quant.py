"""Messages through the Python surface: header round trip, quantisation error bounds, encode errors."""

from __future__ import annotations

import numpy as np
import pytest

from rsdfm import codec


def int8_scales(data: bytes, name: str) -> np.ndarray:
    """The per-channel scales of an int8 tensor, read from an uncompressed message's payload."""
    specs = codec.decode_header(data).tensor_specs
    offset = len(data) - 4 - sum(payload for _, _, _, payload in specs)
    for spec_name, dtype, shape, payload in specs:
        if spec_name == name:
            assert dtype == "int8"
            return np.frombuffer(data, "<f4", count=shape[0], offset=offset)
        offset += payload
    raise KeyError(name)


def test_header_and_tensor_table_round_trip(make_message) -> None:
    data, tensors, header = make_message(quant="f16")
    message = codec.decode(data)
    assert message.header == header
    assert message.version == 1  # maps of real values: the version-1 message (wire-format.md §10)
    assert message.nbytes == len(data) and not message.compressed
    assert [(n, d, tuple(s)) for n, d, s, _ in message.tensor_specs] == [
        ("high", "f16", (4, 24, 32)),
        ("low", "f16", (4, 6, 8)),
    ]
    assert [p for *_, p in message.tensor_specs] == [4 * 24 * 32 * 2, 4 * 6 * 8 * 2]
    assert {name: t.shape for name, t in message.tensors.items()} == {n: t.shape for n, t in tensors.items()}

    head = codec.decode_header(bytearray(data))
    assert head.tensors == {} and head.tensor_specs == message.tensor_specs and head.header == message.header


def test_f32_is_lossless_and_zstd_changes_only_the_size(make_message) -> None:
    data, tensors, header = make_message(quant="f32")
    packed = codec.encode(tensors, header, zstd_level=19)
    assert codec.decode(packed).compressed
    for message in (codec.decode(data), codec.decode(packed)):
        for name, array in tensors.items():
            assert message.tensors[name].dtype == np.float32
            assert np.array_equal(message.tensors[name], array)


def test_f16_is_ieee_half_rounding(bev_tensors, message_header) -> None:
    # Include f16 subnormals (|x| < 6.1e-5), values near the top of the range, and exact halves.
    bev_tensors["high"][0, 0, :4] = [1e-6, -3e-7, 65504.0, 1.0 + 2**-11]
    decoded = codec.decode(codec.encode(bev_tensors, message_header, quant="f16")).tensors
    for name, array in bev_tensors.items():
        assert np.array_equal(decoded[name], array.astype(np.float16).astype(np.float32))


def test_f16_rejects_values_beyond_its_range(bev_tensors, message_header) -> None:
    bev_tensors["low"][1, 2, 3] = 70000.0
    with pytest.raises(codec.EncodeError, match="f16"):
        codec.encode(bev_tensors, message_header, quant="f16")


@pytest.mark.parametrize("zstd_level", [0, 3])
def test_int8_error_is_at_most_half_a_step_per_channel(bev_tensors, message_header, zstd_level: int) -> None:
    high = bev_tensors["high"]
    high[1] = 5.0  # a constant channel
    high[2] = np.maximum(high[2], 0)  # ReLU-like: many exact zeros
    high[3] = -np.abs(high[3])  # all non-positive
    data = codec.encode(bev_tensors, message_header, quant="int8", zstd_level=zstd_level)
    decoded = codec.decode(data).tensors
    scales_by_name = {
        name: int8_scales(codec.encode(bev_tensors, message_header, quant="int8"), name)
        for name in bev_tensors
    }
    for name, array in bev_tensors.items():
        scales = scales_by_name[name].astype(np.float64)
        flat = array.reshape(array.shape[0], -1).astype(np.float64)
        span = np.maximum(flat.max(axis=1), 0) - np.minimum(flat.min(axis=1), 0)
        # The step is the range over 255 levels (rounded up to a float32), not something coarser.
        np.testing.assert_allclose(scales, span / 255, rtol=1e-6)
        error = np.abs(decoded[name].reshape(flat.shape) - flat)
        # Half a step, plus the codes' float32 arithmetic (documented: below 1e-4 of a step).
        bound = scales[:, None] * (0.5 + 1e-4) + np.spacing(np.abs(flat).astype(np.float32))
        assert (error <= bound).all(), name
    assert (decoded["high"][2][high[2] == 0] == 0).all()


def test_int8_all_zero_channel_is_exact(bev_tensors, message_header) -> None:
    bev_tensors["low"][0] = 0.0
    decoded = codec.decode(codec.encode(bev_tensors, message_header, quant="int8")).tensors
    assert not decoded["low"][0].any()


@pytest.mark.parametrize("quant", codec.QUANTS)
@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_input_is_rejected(bev_tensors, message_header, quant: str, bad: float) -> None:
    bev_tensors["low"][3, 5, 7] = bad
    index = np.ravel_multi_index((3, 5, 7), bev_tensors["low"].shape)
    with pytest.raises(codec.EncodeError, match=f"'low' has a non-finite value .* at flat index {index}$"):
        codec.encode(bev_tensors, message_header, quant=quant)


@pytest.mark.parametrize(
    ("options", "match"),
    [
        ({"quant": "int4"}, r"unknown quant 'int4' \(expected one of f32, f16, int8\)"),
        ({"zstd_level": 23}, r"zstd level must be 0 \(off\) or 1..=22, got 23$"),
        ({"zstd_level": -1}, r"zstd level must be 0 \(off\) or 1..=22, got -1$"),
        ({"zstd_level": 3_000_000_000}, r"zstd level must be 0 \(off\) or 1..=22, got 3000000000$"),
    ],
)
def test_bad_encode_options_raise_encode_error(bev_tensors, message_header, options, match) -> None:
    with pytest.raises(codec.EncodeError, match=match):
        codec.encode(bev_tensors, message_header, **options)


def test_bad_tensors_raise_encode_error(bev_tensors, message_header) -> None:
    with pytest.raises(codec.EncodeError, match=r"tensor 'extra' has 5 dimensions \(1..=4 supported\)"):
        codec.encode({**bev_tensors, "extra": np.zeros((1, 1, 1, 1, 5), np.float32)}, message_header)
    with pytest.raises(codec.EncodeError, match="tensor 'scalar' has 0 dimensions"):
        codec.encode({"scalar": np.float32(1.0)}, message_header)
    with pytest.raises(codec.EncodeError, match="tensor 'text' must be an array of numbers"):
        codec.encode({"text": "not a map"}, message_header)
    with pytest.raises(codec.EncodeError, match="names must be str"):
        codec.encode({7: bev_tensors["high"]}, message_header)
    with pytest.raises(TypeError):
        codec.encode(bev_tensors, message_header.as_dict())  # type: ignore[arg-type]
    with pytest.raises(TypeError):
        codec.decode("not bytes")  # type: ignore[arg-type]


def test_any_numeric_maps_are_cast_to_float32_and_any_names_go(message_header) -> None:
    """The wire format carries any named tensors; integer and float64 maps are encoded as float32."""
    maps = {"counts": np.arange(24, dtype=np.int64).reshape(2, 3, 4), "x": np.full((1, 1, 1), 0.1)}
    message = codec.decode(codec.encode(maps, message_header))
    assert message.tensors["counts"].dtype == np.float32
    assert np.array_equal(message.tensors["counts"], maps["counts"].astype(np.float32))
    assert message.tensors["x"][0, 0, 0] == np.float32(0.1)
    empty = codec.decode(codec.encode({}, message_header))
    assert empty.tensors == {} and empty.header == message_header


def test_every_error_kind_is_a_codec_error() -> None:
    kinds = [
        codec.TruncatedError,
        codec.BadMagicError,
        codec.UnsupportedVersionError,
        codec.ChecksumError,
        codec.LimitExceededError,
        codec.InvalidMessageError,
        codec.EncodeError,
        codec.InvalidArgumentError,
        codec.RecordingError,
    ]
    assert all(issubclass(kind, codec.CodecError) and kind is not codec.CodecError for kind in kinds)
    assert len(set(kinds)) == len(kinds)
    assert issubclass(codec.InvalidArgumentError, ValueError)
    assert [k for k in kinds if issubclass(k, ValueError)] == [codec.InvalidArgumentError]
