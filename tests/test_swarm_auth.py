"""Signed envelopes from Python and the command line: keys, rosters, golden vectors, and refusals.

The envelope layout and every check are pinned in the crate (crates/rsdfm-codec/tests/auth.rs); here, what
Python and the CLI add: key files, the roster file, `encode --sign`, `decode --verify`, `keygen`.
"""

from __future__ import annotations

import json
import stat
import subprocess
from pathlib import Path

import numpy as np
import pytest

from rsdfm import codec
from rsdfm.codec import auth
from rsdfm.errors import InputError, UsageError

SIGNED = Path(__file__).resolve().parents[1] / "fixtures" / "wire" / "signed"
# RFC 8032 §7.1 TEST 1: the published key of the golden vectors, written out here independently.
RFC8032_PUBLIC_KEY = "d75a980182b10ab7d54bfed3c964073a0ee172f3daa62325af021a68f707511a"


def golden_roster() -> codec.Roster:
    return auth.load_roster(SIGNED / "roster.json")


def test_golden_envelopes_verify_with_the_committed_roster() -> None:
    manifest = json.loads((SIGNED / "manifest.json").read_text())
    assert golden_roster().public_key(3) == bytes.fromhex(RFC8032_PUBLIC_KEY)
    for vector in manifest["vectors"]:
        data = (SIGNED / vector["file"]).read_bytes()
        session = bytes.fromhex(manifest["session"])
        signed = codec.open_signed(
            data, golden_roster(), channel=vector["channel"], sender=manifest["signer"], session=session
        )
        assert (signed.content, signed.signer, signed.seq, signed.stamp_ns, signed.session) == (
            vector["content"],
            manifest["signer"],
            manifest["seq"],
            manifest["stamp_ns"],
            b"rsdfm-golden-run",
        )
        with pytest.raises(codec.AuthenticationError) as refused:
            codec.open_signed(data, golden_roster(), session=auth.NO_SESSION)
        assert refused.value.reason == "wrong_session"
        assert signed.nbytes == len(data)
    message = (SIGNED / "message.signed.bin").read_bytes()
    bare = (SIGNED.parent / "int8.bin").read_bytes()
    assert codec.open_signed(message, golden_roster()).body == bare
    np.testing.assert_array_equal(
        codec.decode(message, roster=golden_roster()).tensors["high"], codec.decode(bare).tensors["high"]
    )


def test_decode_with_a_roster_refuses_what_it_cannot_trust() -> None:
    message = (SIGNED / "message.signed.bin").read_bytes()
    stranger = codec.Roster({3: codec.SigningKey.generate().public_key})
    with pytest.raises(codec.AuthenticationError) as refused:
        codec.decode(message, roster=stranger)
    assert refused.value.reason == "bad_signature" and isinstance(refused.value, codec.CodecError)
    with pytest.raises(codec.AuthenticationError) as refused:
        codec.decode((SIGNED.parent / "int8.bin").read_bytes(), roster=golden_roster())
    assert refused.value.reason == "unsigned"
    # Without a roster an envelope is not a message at all.
    with pytest.raises(codec.BadMagicError):
        codec.decode(message)
    record = (SIGNED / "record.signed.bin").read_bytes()
    with pytest.raises(codec.InvalidMessageError, match="record"):
        codec.decode(record, roster=golden_roster())


def test_every_reason_is_a_reason_of_the_crate() -> None:
    assert codec.auth.AUTH_REASONS == [
        "unsigned",
        "unknown_signer",
        "sender_mismatch",
        "wrong_channel",
        "wrong_session",
        "bad_signature",
        "replay",
        "stale",
    ]


def test_encode_with_a_signing_key_signs_for_the_senders_collab_channel(
    bev_tensors, message_header: codec.Header
) -> None:
    key = codec.SigningKey.generate()
    roster = codec.Roster({message_header.sender: key.public_key})
    envelope = codec.encode(bev_tensors, message_header, signing_key=key)
    signed = codec.open_signed(envelope, roster, channel=f"uav/{message_header.sender}/collab")
    assert signed.body == codec.encode(bev_tensors, message_header)
    assert codec.decode(envelope, roster=roster).header == message_header


def test_the_verifier_refuses_a_replay_and_keeps_its_state(bev_tensors, message_header) -> None:
    key = codec.SigningKey.generate()
    verifier = codec.Verifier(codec.Roster({message_header.sender: key.public_key}), window_ns=10**9)
    first = codec.encode(bev_tensors, message_header, signing_key=key)
    later = codec.encode(
        bev_tensors,
        message_header.replace(seq=message_header.seq + 1, stamp_ns=message_header.stamp_ns + 1),
        signing_key=key,
    )
    now = message_header.stamp_ns
    assert verifier.admit(first, now).seq == message_header.seq
    with pytest.raises(codec.AuthenticationError) as refused:
        verifier.admit(first, now)
    assert refused.value.reason == "replay"
    with pytest.raises(codec.AuthenticationError) as refused:
        verifier.admit(later, now + 2 * 10**9)
    assert refused.value.reason == "stale"
    assert verifier.last_accepted(message_header.sender) == (message_header.seq, message_header.stamp_ns)
    assert verifier.admit(later, now).seq == message_header.seq + 1


def test_written_keys_are_private_and_the_roster_holds_their_public_halves(tmp_path: Path) -> None:
    directory = tmp_path / "keys"
    roster = auth.write_keys(directory, [1, 2, 3])
    assert stat.S_IMODE(directory.stat().st_mode) == 0o700
    for uav in (1, 2, 3):
        path = auth.key_path(directory, uav)
        assert stat.S_IMODE(path.stat().st_mode) == 0o600
        assert path.read_text().startswith("-----BEGIN PRIVATE KEY-----\n")
        assert auth.load_signing_key(path).public_key == roster.public_key(uav)
    document = json.loads(auth.roster_path(directory).read_text())
    assert document["format"] == "rsdfm-roster/1" and document["algorithm"] == "ed25519"
    assert {int(k): bytes.fromhex(v) for k, v in document["keys"].items()} == {
        uav: roster.public_key(uav) for uav in (1, 2, 3)
    }
    assert auth.load_roster(auth.roster_path(directory)).senders == [1, 2, 3]
    with pytest.raises(UsageError, match="never overwritten"):
        auth.write_keys(directory, [3])


def test_a_key_readable_by_others_is_refused(tmp_path: Path) -> None:
    auth.write_keys(tmp_path, [1])
    path = auth.key_path(tmp_path, 1)
    path.chmod(0o644)
    with pytest.raises(InputError, match="chmod 600"):
        auth.load_signing_key(path)


@pytest.mark.parametrize(
    ("content", "complaint"),
    [
        ("not json", "not JSON"),
        (json.dumps({"format": "something/1"}), "not a roster"),
        (json.dumps({"format": "rsdfm-roster/1", "algorithm": "rsa", "keys": {}}), "algorithm"),
        (json.dumps({"format": "rsdfm-roster/1", "algorithm": "ed25519", "keys": {"1": "abcd"}}), "1"),
        (json.dumps({"format": "rsdfm-roster/1", "algorithm": "ed25519", "keys": {"x": "00" * 32}}), "x"),
        # y = 2 is no point of the curve (crates/rsdfm-codec/tests/auth.rs)
        (
            json.dumps({"format": "rsdfm-roster/1", "algorithm": "ed25519", "keys": {"1": "02" + "00" * 31}}),
            "1",
        ),
    ],
)
def test_a_malformed_roster_is_an_input_error(tmp_path: Path, content: str, complaint: str) -> None:
    path = tmp_path / "roster.json"
    path.write_text(content)
    with pytest.raises(InputError, match=complaint):
        auth.load_roster(path)


def roster_text(entries: str) -> str:
    """A roster document whose "keys" object is ``entries`` written out as JSON text (so that it can hold
    what a dict cannot: a key twice)."""
    return '{"format": "rsdfm-roster/1", "algorithm": "ed25519", "keys": {' + entries + "}}"


KEY_A, KEY_B = (codec.SigningKey.generate().public_key.hex() for _ in range(2))
DEEP = "[" * 200_000 + "]" * 200_000


@pytest.mark.parametrize(
    ("content", "complaint"),
    [
        # One id twice: json.loads would keep the last key, silently replacing the first.
        (roster_text(f'"1": "{KEY_A}", "1": "{KEY_B}"'), "'1' appears twice"),
        ('{"format": "x", ' + roster_text(f'"1": "{KEY_A}"')[1:], "'format' appears twice"),
        # Aliases of sender 1, each of which int() would take for 1.
        *(
            (roster_text(f'"1": "{KEY_A}", "{alias}": "{KEY_B}"'), "not a canonical integer")
            for alias in ("01", " 1", "+1", "1 ", "1_0", "\u0661")
        ),
        (roster_text(f'"0": "{KEY_A}"'), "not a canonical integer"),
        (roster_text('"1": 5'), "not a hex string"),
        # One key for two UAVs.
        (roster_text(f'"1": "{KEY_A}", "2": "{KEY_A}"'), "the key of sender 1"),
        (roster_text(f'"4294967296": "{KEY_A}"'), "bad roster entry"),
        # Nested far deeper than any roster (json would recurse until it overflows), and larger than any.
        (roster_text(f'"1": "{KEY_A}", "x": {DEEP}'), "nested more than 2 deep"),
        (roster_text(f'"1": "{KEY_A}"') + " " * (2 << 20), "more than 1048576 bytes"),
    ],
)
def test_a_roster_that_aliases_or_nests_is_refused(tmp_path: Path, content: str, complaint: str) -> None:
    path = tmp_path / "roster.json"
    path.write_text(content)
    with pytest.raises(InputError, match=complaint) as refused:
        auth.load_roster(path)
    assert "\n" not in str(refused.value)


def test_cli_refuses_an_aliasing_roster_in_one_line(run_rsdfm, tmp_path: Path) -> None:
    path = tmp_path / "roster.json"
    for content, complaint in [
        (roster_text(f'"3": "{KEY_A}", "03": "{KEY_B}"'), "not a canonical integer"),
        (roster_text(f'"3": "{KEY_A}", "x": {DEEP}'), "nested"),
    ]:
        path.write_text(content)
        refused = run_rsdfm(
            "decode", SIGNED / "message.signed.bin", "--verify", path, "-o", tmp_path / "a.npz"
        )
        assert complaint in one_line_error(refused, 3)


def test_decode_verify_checks_the_channel(run_rsdfm, tmp_path: Path) -> None:
    """A message signed for another channel of its sender (its own-BEV stream) is refused unless the
    channel asked for is that one; without --channel, the sender's collaboration channel is expected."""
    key_file = tmp_path / "golden.key"
    key_file.write_bytes((SIGNED / "golden.key").read_bytes())
    key_file.chmod(0o600)
    bare = (SIGNED.parent / "int8.bin").read_bytes()
    local = tmp_path / "local.signed"
    local.write_bytes(codec.sign_message(bare, "uav/3/local", auth.load_signing_key(key_file)))
    roster = SIGNED / "roster.json"
    for channel in ((), ("--channel", "uav/3/collab")):
        refused = run_rsdfm("decode", local, "--verify", roster, *channel, "-o", tmp_path / "a.npz")
        assert "wrong_channel" in one_line_error(refused, 3)
        assert not (tmp_path / "a.npz").exists()
    accepted = run_rsdfm(
        "decode", local, "--verify", roster, "--channel", "uav/3/local", "-o", tmp_path / "c.npz"
    )
    assert accepted.returncode == 0, accepted.stderr.decode()
    golden = run_rsdfm("decode", SIGNED / "message.signed.bin", "--verify", roster, "-o", tmp_path / "d.npz")
    assert golden.returncode == 0, golden.stderr.decode()
    usage = run_rsdfm(
        "decode", SIGNED / "message.signed.bin", "--channel", "uav/3/collab", "-o", tmp_path / "e.npz"
    )
    assert "--verify" in one_line_error(usage, 2)


def one_line_error(result: subprocess.CompletedProcess[bytes], status: int) -> str:
    stderr = result.stderr.decode()
    assert result.returncode == status, stderr
    assert len(stderr.strip().splitlines()) == 1 and "Traceback" not in stderr, stderr
    return stderr


def test_cli_keygen_then_sign_and_verify(run_rsdfm, tmp_path: Path, bev_tensors, message_header) -> None:
    keys = tmp_path / "keys"
    result = run_rsdfm("keygen", "--out", keys, "--uavs", "3")
    assert result.returncode == 0, result.stderr.decode()
    assert {"roster.json", "uav_1.key", "uav_2.key", "uav_3.key", "ca.pem"} <= {
        p.name for p in keys.iterdir()
    }
    npz = tmp_path / "m.npz"
    np.savez(npz, **bev_tensors, **{k: np.asarray(v) for k, v in message_header.as_dict().items()})
    signed = run_rsdfm(
        "encode", npz, "--sign", keys / f"uav_{message_header.sender}.key", "-o", tmp_path / "s"
    )
    assert signed.returncode == 0, signed.stderr.decode()
    envelope = (tmp_path / "s").read_bytes()
    roster = auth.load_roster(keys / "roster.json")
    assert codec.open_signed(envelope, roster, channel=f"uav/{message_header.sender}/collab").signer == 3
    decoded = run_rsdfm("decode", tmp_path / "s", "--verify", keys / "roster.json", "-o", tmp_path / "d.npz")
    assert decoded.returncode == 0, decoded.stderr.decode()
    with np.load(tmp_path / "d.npz") as arrays:
        np.testing.assert_array_equal(arrays["high"], bev_tensors["high"])
    # Signed with UAV 1's key, but the message is sender 3's: the roster's key for 3 does not verify it.
    wrong = run_rsdfm("encode", npz, "--sign", keys / "uav_1.key", "-o", tmp_path / "w")
    assert wrong.returncode == 0
    refused = run_rsdfm("decode", tmp_path / "w", "--verify", keys / "roster.json", "-o", tmp_path / "x.npz")
    assert "bad_signature" in one_line_error(refused, 3)
    assert not (tmp_path / "x.npz").exists()


def test_the_golden_key_file_signs_the_golden_message_again_to_the_same_bytes(tmp_path: Path) -> None:
    key = tmp_path / "golden.key"
    key.write_bytes((SIGNED / "golden.key").read_bytes())
    key.chmod(0o600)
    bare = (SIGNED.parent / "int8.bin").read_bytes()
    again = codec.sign_message(bare, "uav/3/collab", auth.load_signing_key(key), session=b"rsdfm-golden-run")
    assert again == (SIGNED / "message.signed.bin").read_bytes()


def test_cli_refusals_are_one_line(run_rsdfm, tmp_path: Path) -> None:
    message = SIGNED / "message.signed.bin"
    assert "--verify" in one_line_error(run_rsdfm("decode", message, "-o", tmp_path / "a.npz"), 2)
    stranger = tmp_path / "stranger"
    auth.write_keys(stranger, [3])
    verdict = run_rsdfm("decode", message, "--verify", stranger / "roster.json", "-o", tmp_path / "b.npz")
    assert "bad_signature" in one_line_error(verdict, 3)
    missing = run_rsdfm("encode", tmp_path / "none.npz", "--sign", tmp_path / "none.key")
    assert "none.key" in one_line_error(missing, 3)
    again = run_rsdfm("keygen", "--out", stranger, "--uavs", "3")
    assert "never overwritten" in one_line_error(again, 2)
