"""Files, shared by every layer: atomic output (a result file is written beside its target and renamed,
so a reader or a failed run never leaves half a file where a good one was; ``-`` means stdout), a lock
between processes (:func:`exclusive`), and the paths of the files the package ships (``fixtures/…``).
Nothing here is POSIX-only at import: ``fcntl`` is imported where a lock is taken, ``msvcrt`` on Windows."""

from __future__ import annotations

import hashlib
import json
import os
import secrets
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import IO, Any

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
        tmp, fd = _create_beside(path)
    except OSError as exc:
        raise InputError(f"cannot write {path}: {exc.strerror or exc}") from None
    try:
        with os.fdopen(fd, "wb") as file:
            file.write(data)
        os.replace(tmp, path)
    except BaseException as exc:
        tmp.unlink(missing_ok=True)
        if isinstance(exc, OSError):
            raise InputError(f"cannot write {path}: {exc.strerror or exc}") from None
        raise


def _create_beside(path: Path) -> tuple[Path, int]:
    """A new hidden file beside ``path`` and its descriptor, open for writing, with the mode a new file
    gets (0666 less the umask, applied by the system as it creates it)."""
    flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_BINARY", 0)
    while True:
        tmp = path.with_name(f".{path.name}.{secrets.token_hex(4)}.tmp")
        try:
            return tmp, os.open(tmp, flags, 0o666)
        except FileExistsError:
            continue  # another writer's name: draw again


@contextmanager
def exclusive(lock: Path) -> Iterator[None]:
    """Hold an exclusive lock on the file ``lock`` (created, with its folder) for the block, waiting
    for it while another process holds it: ``flock`` on POSIX, a byte-range lock on Windows."""
    lock.parent.mkdir(parents=True, exist_ok=True)
    with lock.open("a") as handle:
        _lock(handle)
        try:
            yield
        finally:
            _unlock(handle)


def _lock(handle: IO[str]) -> None:
    if sys.platform == "win32":
        import msvcrt

        handle.seek(0)  # the lock covers the file's first byte, whatever its length
        while True:
            try:
                msvcrt.locking(handle.fileno(), msvcrt.LK_NBLCK, 1)
                return
            except OSError:
                time.sleep(0.05)  # LK_LOCK gives up after 10 s; a cell's lock is held for hours
    else:
        import fcntl

        fcntl.flock(handle, fcntl.LOCK_EX)


def _unlock(handle: IO[str]) -> None:
    if sys.platform == "win32":
        import msvcrt

        handle.seek(0)
        msvcrt.locking(handle.fileno(), msvcrt.LK_UNLCK, 1)
    else:
        import fcntl

        fcntl.flock(handle, fcntl.LOCK_UN)
