"""The configuration of a collaboration session (``rsdfm demo``), loaded from YAML.

A session file holds one ``session:`` section (a bare mapping is read as that section); ``base:``
inheritance and ``session.KEY=VALUE`` overrides work as for run configs (:mod:`rsdfm.config_base`).
Paths are relative to the package when they do not exist relative to the working directory. The package
links the repository's ``fixtures/`` in as ``rsdfm/fixtures`` (a symlink in a checkout, copied into a wheel
for the demo's dataset and checkpoint, see ``[tool.maturin] include``), so the demo's defaults
(``fixtures/airco-tiny``, ``fixtures/checkpoints/rsdfm-cpu.pt``) resolve from anywhere, installed or not.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, Literal, Self

from pydantic import Field, model_validator

from rsdfm.config import CONFIG_DIR, WireQuant
from rsdfm.config_base import Section, apply_overrides, read_yaml, validate
from rsdfm.errors import UsageError
from rsdfm.files import resolve_path as resolve_path  # the sessions name their files with it
from rsdfm.session.link import LinkConfig

SESSION_CONFIG_DIR = CONFIG_DIR / "sessions"


class SessionConfig(Section):
    """One session: which frames, which checkpoint, what goes on the wire and over which link.

    Attributes:
        data: nuScenes-layout dataset root.
        split: split of ``data`` whose first scene is played.
        scene: scene name to play instead of the split's first.
        frames: number of keyframes to play (from the scene's start).
        checkpoint: the model every UAV runs (each its own instance).
        backend: what runs it: ``torch`` (the checkpoint itself) or ``onnx`` (its export ``onnx``, run by
            onnxruntime: a swarm's UAV processes then import neither torch nor timm).
        onnx: with backend ``onnx``, the directory ``rsdfm export CHECKPOINT --onnx DIR`` wrote of
            ``checkpoint`` (its ``model.json`` must name the checkpoint's SHA-256).
        quant: wire dtype of ``high``/``low`` (f32, f16, int8).
        zstd_level: zstd level over the payload (0: none; 1, the default, is as small as 3 on int8 BEV
            messages and faster).
        link: the per-link channel model.
    """

    data: str = "fixtures/airco-tiny"
    split: str = "val"
    scene: str | None = None
    frames: int = Field(10, ge=1)
    checkpoint: str = "fixtures/checkpoints/rsdfm-cpu.pt"
    backend: Literal["torch", "onnx"] = "torch"
    onnx: str | None = None
    quant: WireQuant = "int8"
    zstd_level: int = 1
    link: LinkConfig = LinkConfig()

    @model_validator(mode="after")
    def _export_for_onnx(self) -> Self:
        if self.backend == "onnx" and self.onnx is None:
            raise ValueError(
                "backend onnx needs session.onnx, a directory of `rsdfm export CHECKPOINT --onnx`"
            )
        return self


def load_session_config(name_or_path: str, overrides: Sequence[str] = ()) -> SessionConfig:
    """A session config: a YAML path, or the name of one in ``rsdfm/configs/sessions`` (e.g. ``demo``),
    with ``session.KEY=VALUE`` overrides applied (e.g. ``session.link.latency_s=0.05``)."""
    values = read_yaml(name_or_path, SESSION_CONFIG_DIR)
    document = values if "session" in values else {"session": values}
    document = apply_overrides(document, overrides)
    unknown = sorted(set(document) - {"session"})
    if unknown:
        raise UsageError(f"unknown config key {unknown[0]} (a session config holds one session section)")
    return session_config_from_dict(document["session"])


def session_config_from_dict(values: dict[str, Any]) -> SessionConfig:
    """Rebuild a session config from its ``to_dict()`` form (e.g. a recording's metadata)."""
    return validate(SessionConfig, values, "session")
