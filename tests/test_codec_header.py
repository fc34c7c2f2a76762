"""The wire header as a type, and the format's constants and topic names, all from the crate.

Expected values come from docs/wire-format.md (and docs/design.md §7 for topics), written out by hand here.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from rsdfm import codec

FIELDS = {
    "sender": 3,
    "seq": 41,
    "stamp_ns": 1_765_000_000_123_456_789,
    "pose": (12.5, -4.25, 0.7),
    "altitude": 61.5,
    "grid": (-12.0, 12.0, -6.0, 12.0, 0.75),
    "window": 4,
}


def test_the_format_constants_are_the_specs() -> None:
    assert (codec.MIN_FORMAT_VERSION, codec.FORMAT_VERSION) == (1, 2)
    assert codec.MAGIC == b"RSDF"
    assert codec.MESSAGE_ENCODING == "rsdfm-collab/2"
    assert codec.QUANTS == ("f32", "f16", "int8")  # dtype codes 0, 1, 2
    assert (*codec.QUANTS, "u8", "u32", "bits") == codec.DTYPES  # dtype codes 0..=5
    assert (codec.CELLS_SUFFIX, codec.VALUES_SUFFIX) == (".cells", ".values")
    assert codec.MAX_ZSTD_LEVEL == 22
    assert codec.MCAP_MAGIC == b"\x89MCAP0\r\n"
    assert codec.Header.FIELDS == ("sender", "seq", "stamp_ns", "pose", "altitude", "grid", "window")


def test_header_holds_its_fields_and_round_trips_through_as_dict() -> None:
    header = codec.Header(**FIELDS)
    assert {name: getattr(header, name) for name in codec.Header.FIELDS} == FIELDS
    assert header.as_dict() == FIELDS and list(header.as_dict()) == list(codec.Header.FIELDS)
    assert codec.Header(**header.as_dict()) == header
    assert isinstance(header.pose, tuple) and isinstance(header.grid, tuple)
    assert repr(header) == (
        "Header(sender=3, seq=41, stamp_ns=1765000000123456789, pose=(12.5, -4.25, 0.7), altitude=61.5, "
        "grid=(-12.0, 12.0, -6.0, 12.0, 0.75), window=4)"
    )


def test_header_takes_any_sequence_and_numpy_scalars() -> None:
    header = codec.Header(
        **{
            **FIELDS,
            "sender": np.uint32(3),
            "seq": np.int64(41),
            "pose": np.array([12.5, -4.25, 0.7]),
            "altitude": 61,
            "grid": list(FIELDS["grid"]),
        }
    )
    assert header == codec.Header(**{**FIELDS, "altitude": 61.0})
    assert type(header.altitude) is float and type(header.sender) is int


def test_header_is_frozen_hashable_and_replace_makes_a_checked_copy() -> None:
    header = codec.Header(**FIELDS)
    with pytest.raises(AttributeError):
        header.sender = 4  # type: ignore[misc]
    moved = header.replace(pose=(0.0, 0.0, -0.0), window=1)
    assert (moved.pose, moved.window, moved.seq) == ((0.0, 0.0, 0.0), 1, 41)
    assert header.window == 4  # the original is unchanged
    assert moved != header and moved == header.replace(pose=(-0.0, 0.0, 0.0), window=1)
    assert hash(moved) == hash(header.replace(pose=(-0.0, 0.0, 0.0), window=1))  # 0.0 == -0.0
    assert len({header, codec.Header(**FIELDS), moved}) == 2
    with pytest.raises(codec.InvalidArgumentError, match="window must be at least 1"):
        header.replace(window=0)
    with pytest.raises(TypeError):
        header.replace(colour="red")


@pytest.mark.parametrize(
    ("changes", "match"),
    [
        ({"sender": -1}, r"sender must be an integer in \[0, 2\^32\), got -1$"),
        ({"sender": 2**32}, r"sender must be an integer in \[0, 2\^32\), got 4294967296$"),
        ({"seq": 1.5}, r"seq must be an integer in \[0, 2\^64\), got 1.5$"),
        ({"stamp_ns": 2**64}, r"stamp_ns must be an integer in \[0, 2\^64\)"),
        ({"stamp_ns": 2**200}, r"stamp_ns must be an integer in \[0, 2\^64\)"),
        ({"window": "4"}, r"window must be an integer in \[0, 2\^32\), got '4'$"),
        ({"window": 0}, "window must be at least 1"),
        ({"pose": (1.0, 2.0)}, r"pose must be 3 numbers \(x, y, yaw\), got \(1.0, 2.0\)$"),
        ({"pose": "xyz"}, "pose must be 3 numbers"),
        ({"pose": (0.0, np.nan, 0.0)}, "pose .* has non-finite values"),
        ({"altitude": float("inf")}, "altitude inf is not finite"),
        ({"altitude": "high"}, "altitude must be a number, got 'high'"),
        (
            {"grid": (0.0, 1.0, 0.0, 1.0)},
            r"grid must be 5 numbers \(x_min, x_max, y_min, y_max, resolution\)",
        ),
        ({"grid": (0.0, -1.0, 0.0, 1.0, 0.5)}, "has an empty extent"),
        ({"grid": (0.0, 1.0, 0.0, 1.0, 0.0)}, "grid resolution must be positive, got 0"),
        ({"grid": (0.0, np.inf, 0.0, 1.0, 0.5)}, "non-finite"),
    ],
)
def test_a_bad_field_is_an_invalid_argument_error_naming_it(changes: dict[str, Any], match: str) -> None:
    with pytest.raises(codec.InvalidArgumentError, match=match) as caught:
        codec.Header(**{**FIELDS, **changes})
    assert isinstance(caught.value, ValueError) and isinstance(caught.value, codec.CodecError)


def test_every_field_is_required_and_keyword_only() -> None:
    for name in codec.Header.FIELDS:
        with pytest.raises(TypeError, match=name):
            codec.Header(**{k: v for k, v in FIELDS.items() if k != name})
    with pytest.raises(TypeError):
        codec.Header(*FIELDS.values())  # type: ignore[misc]


def test_grid_shape_is_the_crates() -> None:
    # 24 m by 18 m at 0.75 m: 32 columns, 24 rows; rounding absorbs float error in the extent.
    assert codec.grid_shape((-12.0, 12.0, -6.0, 12.0, 0.75)) == (24, 32)
    assert codec.grid_shape([0.0, 0.3, 0.0, 0.1 + 0.2, 0.1]) == (3, 3)
    with pytest.raises(codec.InvalidArgumentError, match="has an empty extent"):
        codec.grid_shape((0.0, 0.0, 0.0, 1.0, 1.0))
    with pytest.raises(codec.InvalidArgumentError, match="at least 1 × 1"):
        codec.grid_shape((0.0, 0.4, 0.0, 1.0, 1.0))


def test_collab_topics_are_the_crates() -> None:
    assert codec.collab_topic(7) == "/uav/7/collab"
    assert codec.sender_of_topic("/uav/7/collab") == 7
    assert codec.sender_of_topic(codec.collab_topic(2**32 - 1)) == 2**32 - 1
    for other in ("/uav/7/local", "/uav/07/collab", "/uav/x/collab", "/uav/4294967296/collab", "/tf"):
        assert codec.sender_of_topic(other) is None, other
