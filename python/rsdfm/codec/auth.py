"""Signed envelopes and their keys: who may speak in a swarm (``docs/wire-format.md`` §11, docs/security.md).

The cryptography is the crate's (Ed25519 via ``ed25519-dalek``, :mod:`rsdfm._codec`); this module adds the
names of the channels, the key files and the roster file:

- ``DIR/uav_<id>.key``: UAV ``id``'s private key, PKCS#8 PEM, mode 0600 (a key readable by anybody else
  is refused, as ssh refuses one);
- ``DIR/roster.json``: every UAV's public key, ``{"format": "rsdfm-roster/1", "algorithm": "ed25519",
  "keys": {"<id>": "<64 hex digits>"}}``.

A channel names the stream an envelope was signed for, ``uav/<id>/<stream>``: the swarm's Zenoh key is
``rsdfm/`` + channel, a recording's topic ``/`` + channel.
"""

from __future__ import annotations

import json
import os
import stat
from collections.abc import Iterable
from pathlib import Path

from rsdfm._codec import (
    AUTH_REASONS,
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
    "ROSTER_FORMAT",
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


def load_roster(path: Path) -> Roster:
    """A roster file (``rsdfm-roster/1``).

    Raises:
        InputError: missing, not JSON of that format, or holding a key that is not an Ed25519 public key.
    """
    try:
        document = json.loads(path.read_text())
    except OSError as exc:
        raise InputError(f"cannot read {path}: {exc.strerror or exc}") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise InputError(f"{path}: not JSON ({exc})") from None
    if not isinstance(document, dict) or document.get("format") != ROSTER_FORMAT:
        raise InputError(f'{path}: not a roster (expected "format": "{ROSTER_FORMAT}")')
    if document.get("algorithm") != ALGORITHM or not isinstance(document.get("keys"), dict):
        raise InputError(f'{path}: a roster needs "algorithm": "{ALGORITHM}" and a "keys" object')
    try:
        keys = {int(sender): bytes.fromhex(key) for sender, key in document["keys"].items()}
        return Roster(keys)
    except (TypeError, ValueError, OverflowError, CodecError) as exc:
        # Not an id or not hex, an id beyond u32, or a key the crate refuses (no curve point, weak).
        raise InputError(f"{path}: bad roster entry ({exc})") from None
