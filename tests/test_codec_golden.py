"""The committed golden vectors (fixtures/wire/) through the Python surface, so the format cannot drift.

The crate's own tests hold the same vectors; here they also pin the bindings and the benchmark's
independent numpy encoder to the committed bytes.
"""

from __future__ import annotations

import json
from typing import Any

import numpy as np
import pytest

from conftest import WIRE_FIXTURES
from rsdfm import codec
from rsdfm.bench.codec import numpy_encode

MANIFEST = json.loads((WIRE_FIXTURES / "manifest.json").read_text())


def manifest_header() -> codec.Header:
    return codec.Header(**MANIFEST["header"])


def inputs() -> dict[str, np.ndarray]:
    return {
        name: np.load(WIRE_FIXTURES / MANIFEST["inputs"].replace("<tensor>", name))
        for name in MANIFEST["tensors"]
    }


@pytest.mark.parametrize("vector", MANIFEST["vectors"], ids=lambda v: v["file"])
def test_golden_vector_decodes_to_its_arrays(vector: dict[str, Any]) -> None:
    data = (WIRE_FIXTURES / vector["file"]).read_bytes()
    message = codec.decode(data)
    # Version-1 messages, still written as such by a version-2 encoder (wire-format.md §10).
    assert message.version == MANIFEST["format_version"] == codec.MIN_FORMAT_VERSION
    assert message.compressed == (vector["zstd_level"] > 0)
    expected = {key: tuple(v) if isinstance(v, list) else v for key, v in MANIFEST["header"].items()}
    assert message.header.as_dict() == expected
    stem = vector["file"].removesuffix(".bin")
    for name in MANIFEST["tensors"]:
        expected = np.load(
            WIRE_FIXTURES / MANIFEST["decoded"].replace("<stem>", stem).replace("<tensor>", name)
        )
        assert np.array_equal(message.tensors[name], expected), name
    assert {spec[1] for spec in message.tensor_specs} == {vector["quant"]}


@pytest.mark.parametrize("vector", MANIFEST["vectors"], ids=lambda v: v["file"])
def test_golden_vector_is_reencoded_byte_for_byte(vector: dict[str, Any]) -> None:
    data = (WIRE_FIXTURES / vector["file"]).read_bytes()
    header = manifest_header()
    assert codec.encode(inputs(), header, quant=vector["quant"], zstd_level=vector["zstd_level"]) == data
    if vector["zstd_level"] == 0:
        assert numpy_encode(inputs(), header, quant=vector["quant"]) == data


KINDS = WIRE_FIXTURES / "kinds"
KINDS_MANIFEST = json.loads((KINDS / "manifest.json").read_text())
NUMPY_DTYPES = {"f32": np.float32, "f16": np.float32, "int8": np.float32, "u8": np.uint8, "u32": np.uint32}


def kind_arrays(vector: dict[str, Any], pattern: str) -> dict[str, np.ndarray]:
    """The arrays of a version-2 kind vector, by tensor name: its inputs or what it decodes to."""
    stem = vector["file"].removesuffix(".bin")
    return {
        tensor["name"]: np.load(KINDS / pattern.replace("<stem>", stem).replace("<tensor>", tensor["name"]))
        for tensor in vector["tensors"]
    }


@pytest.mark.parametrize("vector", KINDS_MANIFEST["vectors"], ids=lambda v: v["file"])
def test_kind_vector_decodes_to_its_arrays_of_their_dtypes(vector: dict[str, Any]) -> None:
    message = codec.decode((KINDS / vector["file"]).read_bytes())
    assert message.version == vector["version"] <= KINDS_MANIFEST["format_version"] == codec.FORMAT_VERSION
    assert message.compressed == (vector["zstd_level"] > 0)
    expected_specs = [(t["name"], t["dtype"], tuple(t["shape"])) for t in vector["tensors"]]
    assert [(name, dtype, shape) for name, dtype, shape, _ in message.tensor_specs] == expected_specs
    for name, expected in kind_arrays(vector, KINDS_MANIFEST["decoded"]).items():
        decoded = message.tensors[name]
        spec_dtype = next(t["dtype"] for t in vector["tensors"] if t["name"] == name)
        assert decoded.dtype == expected.dtype == NUMPY_DTYPES.get(spec_dtype, np.bool_), name
        assert decoded.shape == expected.shape and np.array_equal(decoded, expected), name


@pytest.mark.parametrize("vector", KINDS_MANIFEST["vectors"], ids=lambda v: v["file"])
def test_kind_vector_is_reencoded_byte_for_byte(vector: dict[str, Any]) -> None:
    header = codec.Header(**KINDS_MANIFEST["header"])
    inputs = kind_arrays(vector, KINDS_MANIFEST["inputs"])
    data = codec.encode(inputs, header, quant=vector["quant"], zstd_level=vector["zstd_level"])
    assert data == (KINDS / vector["file"]).read_bytes()


SIGNED = WIRE_FIXTURES / "signed"
SIGNED_MANIFEST = json.loads((SIGNED / "manifest.json").read_text())


@pytest.mark.parametrize("vector", SIGNED_MANIFEST["vectors"], ids=lambda v: v["file"])
def test_signed_vector_fields_as_the_crate_reads_them_unverified(vector: dict[str, Any]) -> None:
    """The fields the golden envelope's bytes state, read without a roster, are the manifest's; its body
    is the golden int8 message or the record."""
    data = (SIGNED / vector["file"]).read_bytes()
    fields = codec.envelope_fields(data)
    message, record = (WIRE_FIXTURES / "int8.bin").read_bytes(), SIGNED_MANIFEST["record_body"].encode()
    assert fields == {
        "content": vector["content"],
        "channel": vector["channel"],
        "signer": SIGNED_MANIFEST["signer"],
        "seq": SIGNED_MANIFEST["seq"],
        "stamp_ns": SIGNED_MANIFEST["stamp_ns"],
        "body": message if vector["content"] == "message" else record,
    }
    forged = bytearray(data)
    forged[-1] ^= 0x01  # in the signature: unverified, it reads the same
    assert codec.envelope_fields(bytes(forged)) == fields
    with pytest.raises(codec.TruncatedError, match="the envelope needs"):
        codec.envelope_fields(data[:-1])
    with pytest.raises(codec.LimitExceededError):
        codec.envelope_fields(data, max_bytes=len(data) - 1)
    with pytest.raises(codec.AuthenticationError) as refused:
        codec.envelope_fields(message)
    assert refused.value.reason == "unsigned"
