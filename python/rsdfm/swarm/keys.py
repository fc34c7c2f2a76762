"""The swarm's keys: a directory as `rsdfm keygen` writes it, or a fresh one for a single run."""

from __future__ import annotations

import contextlib
import shutil
import tempfile
from collections.abc import Iterator, Sequence
from pathlib import Path

from rsdfm import codec
from rsdfm.codec import auth
from rsdfm.errors import InputError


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


@contextlib.contextmanager
def key_directory(given: Path | None, uav_ids: Sequence[int]) -> Iterator[Path]:
    """``given`` after checking that it holds every UAV's key and the roster; None: a private temporary
    directory (0700) with fresh keys for this run only, removed afterwards."""
    if given is not None:
        swarm_roster(given, uav_ids)
        for uav in uav_ids:
            uav_key(given, uav)
        yield given
        return
    directory = Path(tempfile.mkdtemp(prefix="rsdfm-swarm-keys-"))
    try:
        auth.write_keys(directory, uav_ids)
        yield directory
    finally:
        shutil.rmtree(directory, ignore_errors=True)
