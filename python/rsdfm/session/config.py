"""The configuration of a collaboration session (``rsdfm demo``), loaded from YAML.

Paths are relative to the package when they do not exist relative to the working directory. The package
links the repository's ``fixtures/`` in as ``rsdfm/fixtures`` (a symlink in a checkout, copied into a wheel
for the demo's dataset and checkpoint, see ``[tool.maturin] include``), so the demo's defaults
(``fixtures/airco-tiny``, ``fixtures/checkpoints/rsdfm-cpu.pt``) resolve from anywhere, installed or not.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from rsdfm.config import CONFIG_DIR, build_dataclass, read_yaml_config
from rsdfm.errors import UsageError
from rsdfm.session.link import LinkConfig

PACKAGE_DIR = Path(__file__).resolve().parents[1]
SESSION_CONFIG_DIR = CONFIG_DIR / "sessions"


@dataclass
class SessionConfig:
    """One session: which frames, which checkpoint, what goes on the wire and over which link.

    Attributes:
        data: nuScenes-layout dataset root.
        split: split of ``data`` whose first scene is played.
        scene: scene name to play instead of the split's first.
        frames: number of keyframes to play (from the scene's start).
        checkpoint: the model every UAV runs (each its own instance).
        quant: wire dtype of ``high``/``low`` (f32, f16, int8).
        zstd_level: zstd level over the payload (0: none).
        link: the per-link channel model.
    """

    data: str = "fixtures/airco-tiny"
    split: str = "val"
    scene: str | None = None
    frames: int = 10
    checkpoint: str = "fixtures/checkpoints/rsdfm-cpu.pt"
    quant: str = "int8"
    zstd_level: int = 3
    link: LinkConfig = field(default_factory=LinkConfig)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def resolve_path(value: str) -> Path:
    """``value`` as given if it exists, else relative to the package (``fixtures/…``: the shipped ones)."""
    path = Path(value)
    if path.exists() or path.is_absolute():
        return path
    return PACKAGE_DIR / path


def load_session_config(name_or_path: str) -> SessionConfig:
    """A session config: a YAML path, or the name of one in ``rsdfm/configs/sessions`` (e.g. ``demo``)."""
    values = read_yaml_config(name_or_path, SESSION_CONFIG_DIR)
    return session_config_from_dict(values.get("session", values))


def session_config_from_dict(values: dict[str, Any]) -> SessionConfig:
    """Rebuild a session config from its ``to_dict()`` form (e.g. a recording's metadata)."""
    try:
        config = build_dataclass(SessionConfig, values, "session.")
    except (TypeError, ValueError) as exc:
        raise UsageError(f"bad session config: {exc}") from None
    if config.quant not in ("f32", "f16", "int8"):
        raise UsageError(f"session.quant must be f32, f16 or int8, not {config.quant!r}")
    if config.frames < 1:
        raise UsageError("session.frames must be at least 1")
    return config
