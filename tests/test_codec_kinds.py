"""What the collaboration baselines send, through the Python surface: byte blobs and labels (uint8),
indices (uint32), masks (bool), empty box lists, handshake vectors and sparse maps of BEV cells
(``docs/wire-format.md`` §3–§4.1, §10). Expectations are computed here with plain numpy, not with the
helpers under test."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from rsdfm import codec
from rsdfm.codec.describe import describe_message, message_table


def wire_cells(message: codec.Message, name: str) -> tuple[str, tuple[int, ...], int]:
    """``(dtype, shape, payload bytes)`` of the cells entry of sparse map ``name`` as it went on the wire."""
    spec = next(s for s in message.tensor_specs if s[0] == name + ".cells")
    return spec[1], spec[2], spec[3]


def random_mask(rng: np.random.Generator, shape: tuple[int, int], count: int) -> np.ndarray:
    mask = np.zeros(shape[0] * shape[1], dtype=bool)
    mask[rng.choice(mask.size, size=count, replace=False)] = True
    return mask.reshape(shape)


def test_uint8_blobs_and_labels_come_back_as_uint8(message_header, rng: np.random.Generator) -> None:
    blob = rng.integers(0, 256, size=1000, dtype=np.uint8)
    labels = np.array([0, 2, 1, 255], dtype=np.uint8)
    data = codec.encode({"image": blob, "labels": labels}, message_header, quant="int8")
    message = codec.decode(data)
    assert message.version == 2
    assert message.tensors["image"].dtype == np.uint8 and np.array_equal(message.tensors["image"], blob)
    assert np.array_equal(message.tensors["labels"], labels)
    # One byte a value: the payload is the blob and the labels, verbatim and in order.
    assert data[-4 - 1004 : -4] == blob.tobytes() + labels.tobytes()
    assert [spec[1:] for spec in message.tensor_specs] == [("u8", (1000,), 1000), ("u8", (4,), 4)]


def test_uint32_and_bool_tensors_of_any_rank_round_trip(message_header, rng: np.random.Generator) -> None:
    ids = rng.integers(0, 2**32, size=(2, 3, 4, 5), dtype=np.uint32)
    flags = rng.random((3, 7)) < 0.5
    message = codec.decode(codec.encode({"ids": ids, "flags": flags}, message_header))
    assert message.tensors["ids"].dtype == np.uint32 and np.array_equal(message.tensors["ids"], ids)
    assert message.tensors["flags"].dtype == np.bool_ and np.array_equal(message.tensors["flags"], flags)
    # 21 booleans in 3 bytes, packed least significant bit first (numpy's little bit order).
    packed = np.packbits(flags.ravel(), bitorder="little")
    assert [spec[1:] for spec in message.tensor_specs][1] == ("bits", (3, 7), 3)
    data = codec.encode({"flags": flags}, message_header)
    assert data[-7:-4] == packed.tobytes()


def test_an_empty_box_list_is_sent_and_received_as_empty(message_header) -> None:
    empty = {
        "boxes": np.zeros((0, 9), np.float32),
        "scores": np.zeros(0, np.float32),
        "labels": np.zeros(0, np.uint8),
    }
    message = codec.decode(codec.encode(empty, message_header, quant="f16"))
    assert {name: (a.dtype, a.shape) for name, a in message.tensors.items()} == {
        "boxes": (np.float32, (0, 9)),
        "scores": (np.float32, (0,)),
        "labels": (np.uint8, (0,)),
    }
    assert all(payload == 0 for *_, payload in message.tensor_specs)
    boxes = np.arange(27, dtype=np.float32).reshape(3, 9)
    full = codec.decode(
        codec.encode(
            {**empty, "boxes": boxes, "scores": np.ones(3), "labels": np.ones(3, np.uint8)}, message_header
        )
    )
    assert np.array_equal(full.tensors["boxes"], boxes)


def test_a_handshake_of_real_vectors_is_a_version_1_message(message_header, rng: np.random.Generator) -> None:
    query = rng.standard_normal(32).astype(np.float32)
    keys = rng.standard_normal((3, 32)).astype(np.float32)
    message = codec.decode(codec.encode({"query": query, "keys": keys}, message_header))
    assert message.version == 1
    assert np.array_equal(message.tensors["query"], query) and np.array_equal(message.tensors["keys"], keys)


@pytest.mark.parametrize("count", [0, 1, 23, 24, 200, 768])
def test_gather_and_scatter_are_inverse_on_the_sent_cells(
    message_header, rng: np.random.Generator, count: int
) -> None:
    rows, cols = codec.grid_shape(message_header.grid)  # 24 × 32 = 768 cells, a 96-byte bitmap
    maps = rng.standard_normal((5, rows, cols)).astype(np.float32)
    mask = random_mask(rng, (rows, cols), count)
    tensors = codec.gather_cells("where", maps, mask)
    message = codec.decode(codec.encode(tensors, message_header))
    assert message.sparse_maps == [("where", 5, count)]
    dense = np.where(mask, maps, 0.0)
    assert np.array_equal(codec.scatter_cells(message, "where"), dense)
    assert np.array_equal(codec.cell_mask(message, "where"), mask)
    # The cells go as the smaller form: 4 bytes a cell below 96 bytes (K < 24), else the bitmap.
    expected = ("u32", (count,), 4 * count) if 4 * count < 96 else ("bits", (rows, cols), 96)
    assert wire_cells(message, "where") == expected
    # Values in row-major cell order, as numpy enumerates the mask.
    rows_of, cols_of = np.nonzero(mask)
    assert np.array_equal(message.tensors["where.values"], maps[:, rows_of, cols_of])


@pytest.mark.parametrize("density", [0.01, 0.05, 0.20])
def test_bytes_of_a_100_by_100_sparse_map(density: float, rng: np.random.Generator) -> None:
    """The numbers of wire-format.md §4.1: a bitmap of 1250 bytes against an index list of 4 bytes a cell."""
    header = codec.Header(
        sender=1, seq=0, stamp_ns=0, pose=(0, 0, 0), altitude=60.0, grid=(-50, 50, -50, 50, 1.0), window=1
    )
    count = round(density * 10_000)
    mask = random_mask(rng, (100, 100), count)
    maps = rng.standard_normal((64, 100, 100)).astype(np.float32)
    message = codec.decode(codec.encode(codec.gather_cells("m", maps, mask), header, quant="f16"))
    bitmap = 4 * count >= math.ceil(10_000 / 8)
    cells_bytes = 1250 if bitmap else 4 * count
    assert wire_cells(message, "m")[2] == cells_bytes
    # Header, the two table entries ("m.cells" [100, 100] or [K]; "m.values" [64, K]), payload, CRC.
    cells_entry = 1 + 7 + 2 + 4 * (2 if bitmap else 1) + 8
    values_entry = 1 + 8 + 2 + 4 * 2 + 8
    assert message.nbytes == 124 + cells_entry + values_entry + cells_bytes + 64 * count * 2 + 4


def test_sparse_map_rules_are_enforced_at_encode(message_header, rng: np.random.Generator) -> None:
    rows, cols = codec.grid_shape(message_header.grid)
    maps = rng.standard_normal((2, rows, cols)).astype(np.float32)
    tensors = codec.gather_cells("m", maps, random_mask(rng, (rows, cols), 100))
    with pytest.raises(codec.EncodeError, match=r"'m.values' has no 'm.cells'"):
        codec.encode({"m.values": tensors["m.values"]}, message_header)
    with pytest.raises(codec.EncodeError, match=r"100 of 768 cells are sent as bits \[24, 32\]"):
        codec.encode(
            {**tensors, "m.cells": np.flatnonzero(tensors["m.cells"]).astype(np.uint32)}, message_header
        )
    with pytest.raises(codec.EncodeError, match=r"has 101 cells set"):
        more = tensors["m.cells"].copy()
        more.flat[np.flatnonzero(~more)[0]] = True
        codec.encode({**tensors, "m.cells": more}, message_header)
    few = codec.gather_cells("m", maps, random_mask(rng, (rows, cols), 3))
    with pytest.raises(codec.EncodeError, match="must increase strictly"):
        codec.encode({**few, "m.cells": few["m.cells"][::-1].copy()}, message_header)
    with pytest.raises(codec.InvalidArgumentError, match=r"are not \[C, Y, X\] and \[Y, X\]"):
        codec.gather_cells("m", maps, np.ones((rows, cols + 1), bool))


def test_scatter_needs_a_decoded_message_with_that_map(message_header, rng: np.random.Generator) -> None:
    rows, cols = codec.grid_shape(message_header.grid)
    data = codec.encode(
        codec.gather_cells("m", np.ones((1, rows, cols)), np.eye(rows, cols, dtype=bool)), message_header
    )
    no_other = r"no decoded sparse map 'other' \(its sparse maps: m\)"
    with pytest.raises(codec.InvalidArgumentError, match=no_other):
        codec.scatter_cells(codec.decode(data), "other")
    with pytest.raises(codec.InvalidArgumentError, match="no decoded sparse map 'm'"):
        codec.cell_mask(codec.decode_header(data), "m")


def test_a_signed_version_2_message_opens_and_decodes(message_header, rng: np.random.Generator) -> None:
    key = codec.SigningKey.generate()
    roster = codec.Roster({message_header.sender: key.public_key})
    tensors = {"image": rng.integers(0, 256, 64, dtype=np.uint8), "labels": np.zeros(0, np.uint8)}
    envelope = codec.encode(tensors, message_header, signing_key=key)
    message = codec.decode(envelope, roster=roster)
    assert message.version == 2 and np.array_equal(message.tensors["image"], tensors["image"])


def test_describe_shows_sparse_maps_and_counts_only_map_channels(
    message_header, rng: np.random.Generator
) -> None:
    rows, cols = codec.grid_shape(message_header.grid)
    mask = random_mask(rng, (rows, cols), 10)
    tensors = {
        **codec.gather_cells("where", rng.standard_normal((6, rows, cols)), mask),
        "boxes": np.zeros((2, 9), np.float32),
    }
    data = codec.encode(tensors, message_header)
    info = describe_message(data, "m.bin")
    assert info["version"] == 2
    assert info["sparse_maps"] == [
        {
            "name": "where",
            "channels": 6,
            "cells": 10,
            "grid_cells": 768,
            "density": 10 / 768,
            "form": "indices",
        }
    ]
    # The dense map the sparse one stands for: 6 fp32 channels on the grid; the box list is no map.
    assert info["full_bev_fp32_bytes"] == 4 * 6 * 768
    assert "sparse map where: 6 channels at 10 of 768 cells (1.3 %), cells as an index list" in message_table(
        info
    )
    assert json.dumps(info)  # the --json form


def test_rsdfm_decode_and_encode_round_trip_a_message_without_maps(
    run_rsdfm, tmp_path: Path, message_header
) -> None:
    data = codec.encode({"labels": np.arange(3, dtype=np.uint8), "scores": np.ones(3)}, message_header)
    (tmp_path / "in.bin").write_bytes(data)
    decoded = run_rsdfm("decode", tmp_path / "in.bin", "-o", tmp_path / "m.npz")
    assert decoded.returncode == 0, decoded.stderr.decode()
    encoded = run_rsdfm("encode", tmp_path / "m.npz")
    assert encoded.returncode == 0, encoded.stderr.decode()
    assert encoded.stdout == data
