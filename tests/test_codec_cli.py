"""`rsdfm encode | decode | inspect` as a user runs them: pipelines, JSON, and one-line errors."""

from __future__ import annotations

import json
import shlex
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from conftest import WIRE_FIXTURES
from rsdfm import codec


@pytest.fixture
def npz_path(tmp_path: Path, bev_tensors, message_header) -> Path:
    """An .npz with every key `rsdfm encode` reads."""
    path = tmp_path / "f.npz"
    np.savez(path, **bev_tensors, **{key: np.asarray(v) for key, v in message_header.as_dict().items()})
    return path


def assert_one_line_error(result: subprocess.CompletedProcess[bytes], status: int) -> str:
    stderr = result.stderr.decode()
    assert result.returncode == status, stderr
    assert len(stderr.strip().splitlines()) == 1 and "Traceback" not in stderr, stderr
    assert not result.stdout
    return stderr


def test_encode_decode_shell_pipeline(tmp_path: Path, npz_path: Path, bev_tensors, message_header) -> None:
    rsdfm = f"{shlex.quote(sys.executable)} -m rsdfm.cli"
    out = tmp_path / "g.npz"
    command = f"{rsdfm} encode {npz_path} --quant int8 | {rsdfm} decode - -o {out}"
    result = subprocess.run(command, shell=True, capture_output=True, timeout=120, check=False)
    assert result.returncode == 0, result.stderr.decode()
    with np.load(out) as decoded:
        assert set(decoded.files) == {"high", "low", *codec.Header.FIELDS}
        for name, array in bev_tensors.items():
            step = (np.maximum(array.max(axis=(1, 2)), 0) - np.minimum(array.min(axis=(1, 2)), 0)) / 255
            assert (np.abs(decoded[name] - array) <= step[:, None, None] * 0.5001 + 1e-6).all()
        for key, value in message_header.as_dict().items():
            assert np.array_equal(decoded[key], np.asarray(value)), key


def test_f32_round_trip_reproduces_the_same_bytes(run_rsdfm, tmp_path: Path, npz_path: Path) -> None:
    first = run_rsdfm("encode", npz_path, "--zstd", "5")
    assert first.returncode == 0, first.stderr.decode()
    assert codec.decode(first.stdout).compressed
    decoded = run_rsdfm("decode", "-", "-o", tmp_path / "g.npz", stdin=first.stdout)
    assert decoded.returncode == 0, decoded.stderr.decode()
    again = run_rsdfm("encode", tmp_path / "g.npz", "-o", tmp_path / "again.bin", "--zstd", "5")
    assert again.returncode == 0 and (tmp_path / "again.bin").read_bytes() == first.stdout


def test_encode_fills_in_defaults(run_rsdfm, tmp_path: Path, bev_tensors) -> None:
    path = tmp_path / "maps.npz"
    np.savez(path, **bev_tensors)
    result = run_rsdfm("encode", path)
    assert result.returncode == 0, result.stderr.decode()
    # Centred at 0.75 m per cell on the largest map (24 × 32 cells); M = 24 / 6 rows of `low`.
    expected = codec.Header(
        sender=0, seq=0, stamp_ns=0, pose=(0, 0, 0), altitude=0, grid=(-12, 12, -9, 9, 0.75), window=4
    )
    assert codec.decode(result.stdout).header == expected
    np.savez(path, full=bev_tensors["high"][:, :, :30], altitude=30.0)
    result = run_rsdfm("encode", path)
    assert result.returncode == 0, result.stderr.decode()
    expected = expected.replace(grid=(-11.25, 11.25, -9, 9, 0.75), window=1, altitude=30)
    assert codec.decode(result.stdout).header == expected


def test_inspect_message_json(run_rsdfm, tmp_path: Path, npz_path: Path) -> None:
    message = tmp_path / "m.bin"
    assert run_rsdfm("encode", npz_path, "-o", message, "--quant", "int8").returncode == 0
    result = run_rsdfm("inspect", message, "--json", "-")
    assert result.returncode == 0, result.stderr.decode()
    info = json.loads(result.stdout)
    size = message.stat().st_size
    assert info["kind"] == "message" and info["wire_bytes"] == size and info["sender"] == 3
    assert [(t["name"], t["dtype"], t["shape"]) for t in info["tensors"]] == [
        ("high", "int8", [4, 24, 32]),
        ("low", "int8", [4, 6, 8]),
    ]
    assert info["ratio_to_fp32_full_bev"] == pytest.approx(size / (2 * 4 * 24 * 32 * 4))
    table = run_rsdfm("inspect", message)
    assert table.returncode == 0 and b"ratio to fp32 full BEV" in table.stdout


def test_inspect_recording_json_complete_and_truncated(run_rsdfm, tmp_path: Path, make_message) -> None:
    path = tmp_path / "s.mcap"
    sizes = {0: 0, 2: 0}
    with codec.Recorder(str(path), {"config": "{}"}) as recorder:
        for frame in range(4):
            for sender in sizes:
                data, _, _ = make_message(sender=sender, seq=frame)
                recorder.write(data, 5_000 + 1_000 * frame + sender)
                sizes[sender] += len(data)
    info = json.loads(run_rsdfm("inspect", path, "--json", "-").stdout)
    assert info["kind"] == "recording" and not info["truncated"]
    assert info["senders"] == {str(s): {"messages": 4, "bytes": n} for s, n in sizes.items()}
    assert info["time_range_ns"] == [5_000, 8_002]
    assert {c["topic"]: c["count"] for c in info["channels"]} == {"/uav/0/collab": 4, "/uav/2/collab": 4}

    piped = json.loads(run_rsdfm("inspect", "-", "--json", "-", stdin=path.read_bytes()).stdout)
    assert piped["senders"] == info["senders"] and piped["file"] == "<stdin>"

    cut = tmp_path / "cut.mcap"
    cut.write_bytes(path.read_bytes()[:-30])
    result = run_rsdfm("inspect", cut)
    assert result.returncode == 0, result.stderr.decode()
    assert b"TRUNCATED" in result.stdout


SIGNED = WIRE_FIXTURES / "signed"


@pytest.mark.parametrize("verify", [False, True])
def test_inspect_describes_a_signed_envelope_and_the_message_inside(run_rsdfm, verify: bool) -> None:
    """The golden envelopes' fields as their manifest states them; the body is the golden int8 message."""
    manifest = json.loads((SIGNED / "manifest.json").read_text())
    roster = ("--verify", SIGNED / "roster.json") if verify else ()
    inner = json.loads(run_rsdfm("inspect", SIGNED.parent / "int8.bin", "--json", "-").stdout)
    for vector in manifest["vectors"]:
        path = SIGNED / vector["file"]
        result = run_rsdfm("inspect", path, *roster, "--json", "-")
        assert result.returncode == 0, result.stderr.decode()
        info = json.loads(result.stdout)
        assert info["kind"] == "envelope" and info["verified"] is verify
        assert (info["signer"], info["seq"], info["stamp_ns"]) == (
            manifest["signer"],
            manifest["seq"],
            manifest["stamp_ns"],
        )
        assert (info["content"], info["channel"]) == (vector["content"], vector["channel"])
        assert info["envelope_bytes"] == path.stat().st_size
        if vector["content"] == "message":
            assert {k: v for k, v in info["body"].items() if k != "file"} == {
                k: v for k, v in inner.items() if k != "file"
            }
        else:
            assert info["body"] == {"kind": "record", "record_bytes": len(manifest["record_body"])}
        table = run_rsdfm("inspect", path, *roster)
        assert table.returncode == 0 and vector["channel"].encode() in table.stdout
        assert (b"signature verified" in table.stdout) is verify


def test_inspect_of_a_forged_or_cut_envelope_is_one_line_and_exit_3(run_rsdfm, tmp_path: Path) -> None:
    data = bytearray((SIGNED / "message.signed.bin").read_bytes())
    data[-1] ^= 0x01  # in the signature: the envelope and its message still read, it no longer verifies
    forged = tmp_path / "forged.bin"
    forged.write_bytes(bytes(data))
    assert run_rsdfm("inspect", forged, "--json", "-").returncode == 0  # unverified, it is described
    stderr = assert_one_line_error(run_rsdfm("inspect", forged, "--verify", SIGNED / "roster.json"), 3)
    assert "signature" in stderr
    cut = tmp_path / "cut.bin"
    cut.write_bytes(bytes(data[:-10]))
    assert "truncated message: the envelope needs" in assert_one_line_error(run_rsdfm("inspect", cut), 3)


def test_corrupt_message_is_one_line_and_exit_3(run_rsdfm, tmp_path: Path, npz_path: Path) -> None:
    message = tmp_path / "m.bin"
    assert run_rsdfm("encode", npz_path, "-o", message).returncode == 0
    data = bytearray(message.read_bytes())
    data[200] ^= 0x10
    message.write_bytes(bytes(data))
    for command in ("decode", "inspect"):
        stderr = assert_one_line_error(run_rsdfm(command, message), 3)
        assert "checksum" in stderr
    assert "truncated" in assert_one_line_error(run_rsdfm("decode", "-", stdin=bytes(data[:50])), 3)


@pytest.mark.parametrize("command", ["encode", "decode", "inspect"])
def test_missing_file_is_exit_3(run_rsdfm, tmp_path: Path, command: str) -> None:
    stderr = assert_one_line_error(run_rsdfm(command, tmp_path / "nope"), 3)
    assert "nope" in stderr


@pytest.mark.parametrize(
    "args",
    [
        ["encode", "f.npz", "--quant", "int4"],
        ["decode"],
        ["inspect", "x", "--bogus"],
        ["encode", "f.npz", "--zstd", "x"],
    ],
)
def test_bad_flags_are_exit_2(run_rsdfm, args: list[str]) -> None:
    result = run_rsdfm(*args)
    assert result.returncode == 2 and "Traceback" not in result.stderr.decode()


@pytest.mark.parametrize("level", ["23", "-1", "3000000000"])
@pytest.mark.parametrize("command", ["encode", "eval"])
def test_out_of_range_zstd_level_is_a_usage_error(
    run_rsdfm, npz_path: Path, command: str, level: str
) -> None:
    # eval rejects the level before it reads its (here missing) checkpoint or data.
    args = [npz_path] if command == "encode" else ["--checkpoint", "missing.pt", "--data", "missing"]
    stderr = assert_one_line_error(run_rsdfm(command, *args, "--zstd", level), 2)
    assert f"--zstd: must be 0 (off) or a level in 1..22, got {level}" in stderr


def test_bad_npz_is_exit_3(run_rsdfm, tmp_path: Path, bev_tensors) -> None:
    path = tmp_path / "bad.npz"
    np.savez(path, pose=np.zeros(3), low=np.zeros(5))
    stderr = assert_one_line_error(run_rsdfm("encode", path), 3)
    assert "no [C, Y, X] map to size the grid by, and no grid and window (keys: low, pose)" in stderr
    np.savez(path, **bev_tensors, pose=np.zeros(2))
    stderr = assert_one_line_error(run_rsdfm("encode", path), 3)
    assert "pose must be 3 numbers (x, y, yaw), got [0.0, 0.0]" in stderr
    np.savez(path, **bev_tensors, sender=np.float64(1.5))
    assert "sender must be an integer" in assert_one_line_error(run_rsdfm("encode", path), 3)
    np.savez(path, **bev_tensors, extra=np.zeros((1, 1, 1, 1, 5)))
    assert "'extra' has 5 dimensions (1..=4 supported)" in assert_one_line_error(run_rsdfm("encode", path), 3)
    bad = dict(bev_tensors)
    bad["high"] = bad["high"].copy()
    bad["high"][0, 0, 0] = np.nan
    np.savez(path, **bad)
    assert "non-finite" in assert_one_line_error(run_rsdfm("encode", path), 3)
    assert "not a readable .npz" in assert_one_line_error(run_rsdfm("encode", "-", stdin=b"garbage"), 3)


def test_failed_run_does_not_clobber_the_output(run_rsdfm, tmp_path: Path) -> None:
    out = tmp_path / "keep.npz"
    out.write_bytes(b"precious")
    corrupt = tmp_path / "corrupt.bin"
    corrupt.write_bytes(b"RSDF" + bytes(300))
    assert_one_line_error(run_rsdfm("decode", corrupt, "-o", out), 3)
    assert out.read_bytes() == b"precious"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["corrupt.bin", "keep.npz"]


_IMPORTS_AFTER_INSPECT = """
import sys
from rsdfm.cli import main
statuses = [main(["inspect", path, "--json", "-"]) for path in sys.argv[1:]]
print(statuses, sorted({name.split(".")[0] for name in sys.modules} & {"torch", "timm"}))
"""


def test_inspect_imports_torch_only_for_a_session_recording(tmp_path: Path, make_message) -> None:
    """A message or a plain recording is described by the codec alone; a recording with session metadata
    is handed to the session layer, which rejects its malformed metadata without loading torch or timm
    (a model is loaded only to replay one)."""
    data, _, _ = make_message()
    message = tmp_path / "m.bin"
    message.write_bytes(data)
    plain, session = tmp_path / "plain.mcap", tmp_path / "session.mcap"
    for path, name in ((plain, "run"), (session, "rsdfm.session")):
        with codec.Recorder(str(path), {"config": "{"}, name=name) as recorder:
            recorder.write(data, 1_000)

    def imports_after_inspecting(*paths: Path) -> str:
        command = [sys.executable, "-c", _IMPORTS_AFTER_INSPECT, *map(str, paths)]
        result = subprocess.run(command, capture_output=True, timeout=120, check=False)
        assert result.returncode == 0, result.stderr.decode()
        return result.stdout.decode().splitlines()[-1]

    assert imports_after_inspecting(message, plain) == "[0, 0] []"
    assert imports_after_inspecting(session) == "[3] []"
