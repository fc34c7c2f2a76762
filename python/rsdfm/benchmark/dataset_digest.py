"""The digest that tells apart two datasets written at one path, for a benchmark cell's identity."""

from __future__ import annotations

import hashlib
from functools import lru_cache
from pathlib import Path

from rsdfm.data.dataset import SPLITS_FILE


def dataset_digest(root: Path) -> str:
    """SHA-256 over the tables of every ``v1.0-*`` directory of ``root`` and its ``splits.json`` (each
    named by its path under the root): what tells apart two datasets written at one path, since another
    simulation rewrites the tables (poses, calibrations, annotations, tokens). The images and the maps'
    rasters, named by the tables' tokens, are not read. Computed once per set of files as ``stat`` sees
    them (inode, size, modification and change times)."""
    files = sorted(path for path in [*root.glob("v1.0-*/*.json"), root / SPLITS_FILE] if path.is_file())
    listing = []
    for path in files:
        stat = path.stat()
        listing.append(
            (path.relative_to(root).as_posix(), stat.st_ino, stat.st_size, stat.st_mtime_ns, stat.st_ctime_ns)
        )
    return _digest_of(root.resolve(), tuple(listing))


@lru_cache(maxsize=8)
def _digest_of(root: Path, listing: tuple[tuple[str, int, int, int, int], ...]) -> str:
    digest = hashlib.sha256()
    for name, *_ in listing:
        digest.update(name.encode() + b"\0" + hashlib.sha256((root / name).read_bytes()).digest())
    return digest.hexdigest()
