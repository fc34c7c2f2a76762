"""Files, shared by every layer: atomic output (a result file is written beside its target and renamed,
so a reader or a failed run never leaves half a file where a good one was; ``-`` means stdout), and the
paths of the files the package ships (``fixtures/…``)."""

from __future__ import annotations

import fcntl
import hashlib
import json
import os
import sys
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from rsdfm.errors import InputError

STDIO = "-"
PACKAGE_DIR = Path(__file__).resolve().parent


def resolve_path(value: str) -> Path:
    """``value`` as given if it exists, else relative to the package (``fixtures/…``: the shipped ones)."""
    path = Path(value)
    if path.exists() or path.is_absolute():
        return path
    return PACKAGE_DIR / path


def file_sha256(path: Path) -> str:
    """Hex SHA-256 of a file's bytes (a checkpoint's: a recording and an ONNX export pin the exact
    weights)."""
    digest = hashlib.sha256()
    with open(path, "rb") as file:
        for block in iter(lambda: file.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def write_json(target: str | Path, document: Any, indent: int | None = 2) -> None:
    """``document`` as JSON to ``target``: a path (written atomically, parents created) or ``-``."""
    write_output(target, (json.dumps(document, indent=indent) + "\n").encode())


def write_output(target: str | Path, data: bytes) -> None:
    """``data`` to stdout for ``-``, else atomically to a file (a temporary beside it, then a rename).

    A failure leaves any existing file at ``target`` untouched; unwritable places are an InputError.
    """
    if str(target) == STDIO:
        sys.stdout.buffer.write(data)
        sys.stdout.buffer.flush()
        return
    path = Path(target)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    except OSError as exc:
        raise InputError(f"cannot write {path}: {exc.strerror or exc}") from None
    try:
        with os.fdopen(fd, "wb") as file:
            file.write(data)
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes 0600; a result file gets the usual mode
        os.replace(tmp, path)
    except BaseException as exc:
        Path(tmp).unlink(missing_ok=True)
        if isinstance(exc, OSError):
            raise InputError(f"cannot write {path}: {exc.strerror or exc}") from None
        raise


def _umask() -> int:
    """The process umask (reading it means setting it, so it is set straight back)."""
    mask = os.umask(0)
    os.umask(mask)
    return mask


@contextmanager
def exclusive(lock: Path, wait: bool = True) -> Iterator[bool]:
    """Hold an exclusive ``flock`` on ``lock`` (created, with its folder) for the block; yields whether
    it is held: always after waiting for it, or (``wait=False``) only if no other process held it."""
    lock.parent.mkdir(parents=True, exist_ok=True)
    with lock.open("a") as handle:
        try:
            fcntl.flock(handle, fcntl.LOCK_EX if wait else fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            yield False
            return
        try:
            yield True
        finally:
            fcntl.flock(handle, fcntl.LOCK_UN)
