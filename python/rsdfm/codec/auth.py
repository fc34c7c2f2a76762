"""Signed envelopes and their keys: who may speak in a swarm (``docs/wire-format.md`` §11, docs/security.md).

The cryptography is the crate's (Ed25519 via ``ed25519-dalek``, :mod:`rsdfm._codec`); this module adds the
names of the channels, the key files and the roster file:

- ``DIR/uav_<id>.key``: UAV ``id``'s private key, PKCS#8 PEM, mode 0600 (a key readable by anybody else
  is refused, as ssh refuses one);
- ``DIR/roster.json``: every UAV's public key, ``{"format": "rsdfm-roster/1", "algorithm": "ed25519",
  "keys": {"<id>": "<64 hex digits>"}}``: ids are canonical decimal integers (``"3"``, never ``"03"``,
  ``"+3"`` or ``" 3"``), no key of the document appears twice, and no public key is two UAVs'.

A channel names the stream an envelope was signed for, ``uav/<id>/<stream>``: the swarm's Zenoh key is
``rsdfm/`` + channel, a recording's topic ``/`` + channel.
"""

from __future__ import annotations

import json
import os
import re
import stat
from collections.abc import Iterable
from pathlib import Path
from typing import Any

from rsdfm._codec import (
    AUTH_REASONS,
    SESSION_LEN,
    SIGNED_MAGIC,
    SIGNED_VERSION,
    AuthenticationError,
    CodecError,
    Roster,
    Signed,
    SigningKey,
    Verifier,
    open_signed,
    sign_message,
    sign_record,
)
from rsdfm.errors import InputError, UsageError

__all__ = [
    "AUTH_REASONS",
    "NO_SESSION",
    "ROSTER_FORMAT",
    "SESSION_LEN",
    "SIGNED_MAGIC",
    "SIGNED_VERSION",
    "AuthenticationError",
    "Roster",
    "Signed",
    "SigningKey",
    "Verifier",
    "channel",
    "key_path",
    "load_roster",
    "load_signing_key",
    "open_signed",
    "roster_document",
    "roster_path",
    "sign_message",
    "sign_record",
    "write_keys",
    "write_signing_key",
]

ROSTER_FORMAT = "rsdfm-roster/1"
ALGORITHM = "ed25519"
#: The session of an envelope bound to no run: what ``rsdfm encode --sign`` writes.
NO_SESSION = bytes(SESSION_LEN)
#: A roster file is a few hundred bytes per UAV: anything larger, or nested deeper, is no roster.
MAX_ROSTER_BYTES = 1 << 20
MAX_ROSTER_DEPTH = 2
#: A sender id as a roster writes it: a canonical decimal integer from 1 (no sign, zero or space first).
_CANONICAL_ID = re.compile(r"[1-9][0-9]*")


def channel(sender: int, stream: str) -> str:
    """The channel of one of a UAV's streams, e.g. ``uav/3/collab``."""
    return f"uav/{sender}/{stream}"


def key_path(directory: Path, sender: int) -> Path:
    return directory / f"uav_{sender}.key"


def roster_path(directory: Path) -> Path:
    return directory / "roster.json"


def roster_document(roster: Roster) -> dict[str, object]:
    """The JSON form of a roster (``rsdfm-roster/1``)."""
    keys = {str(sender): key.hex() for sender in roster.senders if (key := roster.public_key(sender))}
    return {"format": ROSTER_FORMAT, "algorithm": ALGORITHM, "keys": keys}


def write_keys(directory: Path, senders: Iterable[int]) -> Roster:
    """Generate a key pair per sender: private keys (0600) and the roster into ``directory`` (made 0700).

    Raises:
        UsageError: a key or roster file already exists there (keys are never overwritten).
    """
    senders = list(senders)
    paths = [key_path(directory, sender) for sender in senders] + [roster_path(directory)]
    existing = [str(path) for path in paths if path.exists()]
    if existing:
        raise UsageError(f"{existing[0]} already exists; keys are never overwritten")
    directory.mkdir(mode=0o700, parents=True, exist_ok=True)
    roster = Roster({sender: write_signing_key(key_path(directory, sender)).public_key for sender in senders})
    roster_path(directory).write_text(json.dumps(roster_document(roster), indent=2) + "\n")
    return roster


def write_signing_key(path: Path) -> SigningKey:
    """A fresh key, written to ``path`` (which must not exist) as PKCS#8 PEM with mode 0600."""
    key = SigningKey.generate()
    # Created with mode 0600 in one step: the key is never readable by others, not even briefly.
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "w") as file:
        file.write(key.to_pem())
    return key


def load_signing_key(path: Path) -> SigningKey:
    """A private key file; one that other users may read (mode not 0600 or stricter) is refused.

    Raises:
        InputError: missing, readable by others, or not an Ed25519 PKCS#8 PEM key.
    """
    try:
        mode = path.stat().st_mode
        if mode & (stat.S_IRWXG | stat.S_IRWXO):
            raise InputError(
                f"{path} is accessible by other users (mode {stat.filemode(mode)}); chmod 600 it"
            )
        text = path.read_text()
    except OSError as exc:
        raise InputError(f"cannot read {path}: {exc.strerror or exc}") from None
    except UnicodeDecodeError:
        raise InputError(f"{path}: not a PEM text file") from None
    try:
        return SigningKey.from_pem(text)
    except CodecError as exc:
        raise InputError(f"{path}: {exc}") from None


class _DuplicateKey(ValueError):
    pass


def _without_duplicates(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    """A JSON object's pairs as a dict, refusing a key that appears twice (json would keep the last)."""
    document: dict[str, Any] = {}
    for key, value in pairs:
        if key in document:
            raise _DuplicateKey(key)
        document[key] = value
    return document


def _depth(text: str) -> int:
    """How deeply the JSON ``text`` nests arrays and objects (strings skipped), in one pass without
    recursion: json's own parser recurses and would overflow on a hostile document first."""
    depth = deepest = 0
    in_string = escaped = False
    for char in text:
        if in_string:
            escaped, in_string = (False, True) if escaped else (char == "\\", char != '"')
        elif char == '"':
            in_string = True
        elif char in "[{":
            depth += 1
            deepest = max(deepest, depth)
        elif char in "]}":
            depth -= 1
    return deepest


def _roster_keys(document: dict[str, Any], path: Path) -> dict[int, bytes]:
    """``keys`` of a roster document as sender → public key bytes."""
    keys = {}
    for sender, key in document["keys"].items():
        if not _CANONICAL_ID.fullmatch(sender):
            raise InputError(f"{path}: sender id {sender!r} is not a canonical integer (1, 2, ...)")
        if not isinstance(key, str):
            raise InputError(f"{path}: the key of sender {sender} is not a hex string")
        try:
            keys[int(sender)] = bytes.fromhex(key)
        except ValueError:
            raise InputError(f"{path}: the key of sender {sender} is not hex") from None
    return keys


def load_roster(path: Path) -> Roster:
    """A roster file (``rsdfm-roster/1``), checked before anything of it is trusted: at most
    :data:`MAX_ROSTER_BYTES` and :data:`MAX_ROSTER_DEPTH` deep, no duplicate key, canonical ids, one key
    per UAV and a key per UAV that the crate accepts.

    Raises:
        InputError: any of that, in one line.
    """
    try:
        with path.open("rb") as file:
            data = file.read(MAX_ROSTER_BYTES + 1)
    except OSError as exc:
        raise InputError(f"cannot read {path}: {exc.strerror or exc}") from None
    if len(data) > MAX_ROSTER_BYTES:
        raise InputError(f"{path}: more than {MAX_ROSTER_BYTES} bytes: not a roster")
    try:
        text = data.decode()
    except UnicodeDecodeError:
        raise InputError(f"{path}: not UTF-8 text") from None
    if _depth(text) > MAX_ROSTER_DEPTH:
        raise InputError(f"{path}: nested more than {MAX_ROSTER_DEPTH} deep: not a roster")
    try:
        document = json.loads(text, object_pairs_hook=_without_duplicates)
    except _DuplicateKey as exc:
        raise InputError(f"{path}: the key {exc.args[0]!r} appears twice") from None
    except json.JSONDecodeError as exc:
        raise InputError(f"{path}: not JSON ({exc})") from None
    if not isinstance(document, dict) or document.get("format") != ROSTER_FORMAT:
        raise InputError(f'{path}: not a roster (expected "format": "{ROSTER_FORMAT}")')
    if document.get("algorithm") != ALGORITHM or not isinstance(document.get("keys"), dict):
        raise InputError(f'{path}: a roster needs "algorithm": "{ALGORITHM}" and a "keys" object')
    keys = _roster_keys(document, path)
    try:
        return Roster(keys)
    except (OverflowError, CodecError) as exc:
        # An id beyond u32, or a key the crate refuses (no curve point, weak, another sender's).
        raise InputError(f"{path}: bad roster entry ({exc})") from None
