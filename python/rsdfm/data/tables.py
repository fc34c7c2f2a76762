"""Reading nuScenes-layout tables: ours (from `rsdfm simulate`) and Air-Co-Pred's "UAVs as cameras of one
sample" layout, which use the same tables.

:class:`NuScenesTables` loads every table once, indexes rows by token and checks that every reference
resolves, so a broken dataset fails at load time with the file and token named, not later in a worker.
"""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

from rsdfm.errors import InputError

REQUIRED_TABLES = (
    "scene",
    "sample",
    "sample_data",
    "calibrated_sensor",
    "ego_pose",
    "sensor",
    "sample_annotation",
    "instance",
    "category",
)
OPTIONAL_TABLES = ("attribute", "visibility", "log", "map")

# Foreign keys checked at load: (table, field, referenced table). Empty strings mean "none" (prev/next).
_REFERENCES = (
    ("scene", "first_sample_token", "sample"),
    ("scene", "last_sample_token", "sample"),
    ("sample", "scene_token", "scene"),
    ("sample", "prev", "sample"),
    ("sample", "next", "sample"),
    ("sample_data", "sample_token", "sample"),
    ("sample_data", "ego_pose_token", "ego_pose"),
    ("sample_data", "calibrated_sensor_token", "calibrated_sensor"),
    ("sample_data", "prev", "sample_data"),
    ("sample_data", "next", "sample_data"),
    ("calibrated_sensor", "sensor_token", "sensor"),
    ("sample_annotation", "sample_token", "sample"),
    ("sample_annotation", "instance_token", "instance"),
    ("sample_annotation", "prev", "sample_annotation"),
    ("sample_annotation", "next", "sample_annotation"),
    ("instance", "category_token", "category"),
    ("instance", "first_annotation_token", "sample_annotation"),
    ("instance", "last_annotation_token", "sample_annotation"),
)


def channel_sort_key(channel: str) -> tuple:
    """Natural order of channel names: UAV_2 before UAV_10, UAV_1_2 before UAV_2 (Air-Co-Pred's names)."""
    return tuple(int(part) if part.isdigit() else part for part in re.split(r"(\d+)", channel))


def find_version_dir(root: Path, version: str | None = None) -> Path:
    """The table directory: ``root/<version>`` or, without a version, the single ``root/v1.0-*``."""
    if version is not None:
        path = root / version
        if not path.is_dir():
            raise InputError(f"{path}: no such table directory")
        return path
    candidates = sorted(p for p in root.glob("v1.0-*") if p.is_dir())
    if not candidates:
        raise InputError(f"{root}: no nuScenes table directory (v1.0-*) found")
    if len(candidates) > 1:
        names = ", ".join(p.name for p in candidates)
        raise InputError(f"{root}: several table directories ({names}); choose one with DataConfig.version")
    return candidates[0]


class NuScenesTables:
    """All tables of one nuScenes-layout dataset, indexed by token."""

    def __init__(self, root: Path | str, version: str | None = None) -> None:
        self.root = Path(root)
        self.table_dir = find_version_dir(self.root, version)
        self.tables: dict[str, list[dict[str, Any]]] = {}
        for name in REQUIRED_TABLES:
            self.tables[name] = self._read(name, required=True)
        for name in OPTIONAL_TABLES:
            self.tables[name] = self._read(name, required=False)
        self.by_token: dict[str, dict[str, dict[str, Any]]] = {}
        for name, rows in self.tables.items():
            index: dict[str, dict[str, Any]] = {}
            for i, row in enumerate(rows):
                tok = row.get("token")
                if not isinstance(tok, str):
                    raise InputError(f"{self.table_dir / (name + '.json')}: row {i} has no token")
                index[tok] = row
            self.by_token[name] = index
        self._check_references()

    def _read(self, name: str, required: bool) -> list[dict[str, Any]]:
        path = self.table_dir / f"{name}.json"
        if not path.is_file():
            if required:
                raise InputError(f"{path}: missing table '{name}'")
            return []
        try:
            with open(path) as f:
                rows = json.load(f)
        except json.JSONDecodeError as exc:
            raise InputError(f"{path}: not valid JSON ({exc.msg} at line {exc.lineno})") from None
        if not isinstance(rows, list):
            raise InputError(f"{path}: expected a JSON list of rows")
        return rows

    def _check_references(self) -> None:
        for table, field, target in _REFERENCES:
            index = self.by_token[target]
            for row in self.tables[table]:
                ref = row.get(field, "")
                if ref == "" or ref is None:
                    if field in ("prev", "next"):
                        continue
                    raise InputError(
                        f"{self.table_dir / (table + '.json')}: {table} {row['token']} has no {field}"
                    )
                if ref not in index:
                    raise InputError(
                        f"{self.table_dir / (table + '.json')}: {table} {row['token']} refers to "
                        f"{field} {ref}, which is not in {target}.json"
                    )

    def get(self, table: str, tok: str) -> dict[str, Any]:
        """The row of ``table`` with token ``tok`` (InputError naming both when absent)."""
        try:
            return self.by_token[table][tok]
        except KeyError:
            raise InputError(f"{self.table_dir / (table + '.json')}: no {table} with token {tok}") from None

    def scene_samples(self, scene: dict[str, Any]) -> list[dict[str, Any]]:
        """The samples of a scene in time order, following ``next`` from the first sample."""
        samples, tok, seen = [], scene["first_sample_token"], set()
        while tok:
            if tok in seen:
                raise InputError(
                    f"{self.table_dir / 'sample.json'}: sample chain of scene {scene['token']} loops at {tok}"
                )
            seen.add(tok)
            sample = self.get("sample", tok)
            samples.append(sample)
            tok = sample.get("next", "")
        return samples
