"""The swarm's keys: a directory as `rsdfm keygen` writes it (or a fresh one for a single run), and the key
the recorder signs its heartbeats with, made for each run."""

from __future__ import annotations

import contextlib
import tempfile
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

from rsdfm import codec
from rsdfm.codec import auth
from rsdfm.errors import InputError
from rsdfm.swarm.network import RECORDER, TlsFiles


def swarm_roster(directory: Path, uav_ids: Sequence[int]) -> codec.Roster:
    """The roster of ``directory`` restricted to the swarm's UAVs: a key for anybody else is not trusted.

    Raises:
        InputError: the roster is missing, malformed, or has no key for one of the UAVs.
    """
    roster = auth.load_roster(auth.roster_path(directory))
    missing = [uav for uav in uav_ids if uav not in roster]
    if missing:
        raise InputError(f"{auth.roster_path(directory)} has no key for UAV {missing[0]}")
    return codec.Roster({uav: key for uav in uav_ids if (key := roster.public_key(uav)) is not None})


def uav_key(directory: Path, uav: int) -> codec.SigningKey:
    """UAV ``uav``'s private key from ``directory`` (InputError if missing or readable by others)."""
    return auth.load_signing_key(auth.key_path(directory, uav))


@dataclass(frozen=True)
class Trust:
    """Who may speak in one run: the UAVs' public keys, the recorder's (member 0, made for the run), and
    the run id every envelope of the run is signed for."""

    roster: codec.Roster
    recorder_key: bytes
    run: bytes

    def roster_of(self, members: Sequence[int]) -> codec.Roster:
        """The keys of ``members`` only (the recorder is member 0): a receiver trusts nobody else."""
        keys = {
            **{uav: self.roster.public_key(uav) for uav in self.roster.senders},
            RECORDER: self.recorder_key,
        }
        return codec.Roster({member: key for member in members if (key := keys.get(member)) is not None})


@dataclass(frozen=True)
class RunKeys:
    """The keys of one run: the UAVs' key directory, and the recorder's private key file and public key."""

    directory: Path
    recorder_key: Path
    recorder_public: bytes


def write_swarm_keys(directory: Path, uav_ids: Sequence[int]) -> None:
    """What ``rsdfm keygen`` writes: every UAV's signing key and the roster, the swarm's CA and a TLS
    certificate for each UAV and the recorder."""
    from rsdfm.swarm.certificates import write_certificates

    auth.write_keys(directory, uav_ids)
    write_certificates(directory, (RECORDER, *uav_ids))


@contextlib.contextmanager
def run_keys(given: Path | None, uav_ids: Sequence[int], tls: bool) -> Iterator[RunKeys]:
    """The UAVs' keys of ``given`` after checking that it holds every UAV's key and the roster, and with
    ``tls`` every member's certificate (None: fresh keys and certificates for this run only), and a fresh
    recorder signing key; in a private temporary directory (0700), removed afterwards (``given`` itself
    is left as it is)."""
    if given is not None:
        swarm_roster(given, uav_ids)
        for uav in uav_ids:
            uav_key(given, uav)
        if tls:
            for member in (RECORDER, *uav_ids):
                TlsFiles.of(given, member)
    with tempfile.TemporaryDirectory(prefix="rsdfm-swarm-", ignore_cleanup_errors=True) as temporary:
        run = Path(temporary)
        directory = given
        if directory is None:
            directory = run / "keys"
            write_swarm_keys(directory, uav_ids)
        recorder = auth.write_signing_key(run / "recorder.key")
        yield RunKeys(directory, run / "recorder.key", recorder.public_key)
