"""The machinery of every rsdfm config: typed sections, YAML files with ``base:``, overrides, one-line errors.

A config is a tree of :class:`Section` (frozen pydantic models that reject unknown keys). It is read as a
plain mapping by :func:`read_yaml` (which resolves ``base:`` inheritance), edited by
:func:`apply_overrides` (``KEY=VALUE`` strings, e.g. from ``--set``), and turned into sections by
:func:`validate`, which reports the first problem as one :class:`~rsdfm.errors.UsageError` line naming
its key, so that no pydantic traceback reaches a user.

A section may be *tagged*: a mapping whose :data:`TAG` key names which kind of section it is (a run
config's ``model.collaboration: {method: v2vnet, rounds: 2}``). Layering one that names another kind over
it replaces it rather than merging into it, so ``--set model.collaboration.method=v2vnet`` over RS-DFM's
settings gives V2VNet's defaults, not V2VNet with RS-DFM's keys.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any, Self, TypeVar

from pydantic import BaseModel, ConfigDict, ValidationError
from pydantic_core import ErrorDetails

from rsdfm.errors import UsageError

SectionT = TypeVar("SectionT", bound="Section")
#: The key that names the kind of a tagged section (see the module docstring).
TAG = "method"


class Section(BaseModel):
    """A config section: typed, immutable, and strict about its keys."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    def to_dict(self) -> dict[str, Any]:
        """Plain data (mappings, lists, numbers, strings): the form saved in checkpoints and recordings."""
        return self.model_dump(mode="json")

    def replace(self, **changes: Any) -> Self:
        """A copy with some fields changed, validated like a freshly loaded section."""
        return validate(type(self), {**dict(self), **changes})


def validate(cls: type[SectionT], values: Any, where: str = "") -> SectionT:
    """``cls`` built from a mapping; the first problem becomes a one-line :class:`UsageError`.

    ``where`` is the dotted key of the section in its file (e.g. ``session``), so messages name the key
    as the user wrote it.
    """
    try:
        return cls.model_validate(values)
    except ValidationError as exc:
        errors = exc.errors()
        more = f" (and {len(errors) - 1} more)" if len(errors) > 1 else ""
        raise UsageError(describe_error(errors[0], where) + more) from None


def describe_error(error: ErrorDetails, where: str = "") -> str:
    """One line for one pydantic error: the dotted key, what is wrong and, for a bad value, the value."""
    key = where
    for part in error["loc"]:
        key += f"[{part}]" if isinstance(part, int) else f"{'.' if key else ''}{part}"
    if error["type"] == "extra_forbidden":
        return f"unknown config key {key}"
    message = error["msg"].removeprefix("Value error, ")
    message = message[:1].lower() + message[1:]
    if error["type"] != "value_error":
        message += f" (got {error['input']!r})"
    return f"config key {key}: {message}" if key else f"config: {message}"


def merge(base: dict[str, Any], override: dict[str, Any]) -> dict[str, Any]:
    """``base`` with ``override`` applied key by key: mappings merge recursively, anything else replaces,
    and so does a tagged mapping over one that names another kind (:data:`TAG`)."""
    merged = dict(base)
    for key, value in override.items():
        old = merged.get(key)
        if isinstance(value, dict) and isinstance(old, dict) and not _other_kind(old, value):
            merged[key] = merge(old, value)
        else:
            merged[key] = value
    return merged


def _other_kind(base: dict[str, Any], override: dict[str, Any]) -> bool:
    """Whether both mappings name their kind and the kinds differ."""
    return TAG in base and TAG in override and base[TAG] != override[TAG]


def read_yaml(name_or_path: str, directory: Path, seen: tuple[str, ...] = ()) -> dict[str, Any]:
    """The mapping in a YAML config: a path, or a name (no suffix) of a file in ``directory``.

    A ``base: NAME`` key inherits from another config, looked up beside the file first, then in
    ``directory``; the file's own values override the base's.
    """
    import yaml

    path = Path(name_or_path)
    if not path.suffix:
        path = directory / f"{name_or_path}.yaml"
    if not path.is_file():
        available = ", ".join(sorted(p.stem for p in directory.glob("*.yaml")))
        raise UsageError(f"no config {name_or_path!r} (a path, or one of: {available})")
    if str(path.resolve()) in seen:
        raise UsageError(f"config {path} inherits from itself")
    try:
        values = yaml.safe_load(path.read_text()) or {}
    except yaml.YAMLError as exc:
        raise UsageError(f"config {path} is not valid YAML: {' '.join(str(exc).split())}") from None
    if not isinstance(values, dict):
        raise UsageError(f"config {path} must be a mapping")
    base = values.pop("base", None)
    if base is not None:
        beside = path.parent / f"{base}.yaml"
        base_ref = str(beside) if beside.is_file() else str(base)
        values = merge(read_yaml(base_ref, directory, (*seen, str(path.resolve()))), values)
    return values


def parse_override(override: str) -> dict[str, Any]:
    """``"model.gbg.num_bins=48"`` → ``{"model": {"gbg": {"num_bins": 48}}}``; the value is read as YAML
    (``1e-3``, ``true``, ``[2, 2, 4]``, ``null``, ``{window: 8}``)."""
    import yaml

    key, equals, text = override.partition("=")
    parts = key.strip().split(".")
    if not equals or not all(parts):
        raise UsageError(f"override {override!r} must be KEY=VALUE with a dotted KEY (e.g. train.lr=1e-3)")
    try:
        value: Any = yaml.safe_load(text)
    except yaml.YAMLError:
        raise UsageError(f"override {override!r}: the value is not valid YAML") from None
    for part in reversed(parts):
        value = {part: value}
    return value


def apply_overrides(values: dict[str, Any], overrides: Sequence[str]) -> dict[str, Any]:
    """``values`` with every ``KEY=VALUE`` override applied in order (unknown keys and bad values are
    rejected when the result is validated)."""
    for override in overrides:
        values = merge(values, parse_override(override))
    return values
