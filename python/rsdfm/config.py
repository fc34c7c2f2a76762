"""Run configuration: one dataclass tree per run, loaded from YAML and saved into every checkpoint.

A config file may name another with ``base: NAME`` and override only what differs; the tree is merged
key by key. Names resolve to ``python/rsdfm/configs/NAME.yaml``; anything else is read as a path.
Unknown keys are a usage error, so a typo cannot silently fall back to a default.
"""

from __future__ import annotations

import dataclasses
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from rsdfm.data.config import CLASSES
from rsdfm.errors import UsageError

CONFIG_DIR = Path(__file__).parent / "configs"


@dataclass
class BevConfig:
    """The BEV grid of every UAV ground frame (metres): long range [-half_extent, half_extent]², z range
    pooled into the BEV, and the short-range evaluation window."""

    half_extent: float = 75.0
    resolution: float = 0.75
    z_min: float = 0.0
    z_max: float = 10.0
    short_half_extent: float = 37.5


@dataclass
class EncoderConfig:
    """timm Swin backbone (no pretrained weights) and the neck that brings stages to one stride."""

    image_height: int = 256
    image_width: int = 704
    embed_dim: int = 96
    depths: tuple[int, ...] = (2, 2, 6, 2)
    num_heads: tuple[int, ...] = (3, 6, 12, 24)
    window_size: int = 7
    drop_path: float = 0.1
    # Stage indices fused by the neck; the first one sets the feature stride (stage k has stride 4·2^k).
    neck_stages: tuple[int, ...] = (1, 2)
    neck_channels: int = 128


@dataclass
class GbgConfig:
    """Depth distribution of the view transform.

    ``relative``: bins in (0, 1) scaled by the ground-plane bound D(u, v) (the paper's GBG);
    ``height``: bins uniform in height above ground in [z_min, z_max] (the DHD variant);
    ``absolute``: bins uniform in metric depth in [min_depth, max_depth] (plain LSS).
    """

    depth_bins: str = "relative"
    num_bins: int = 100
    min_depth: float = 1.0
    max_depth: float = 250.0


@dataclass
class HlfdcConfig:
    """High/low-frequency decoupled exchange. ``enabled: false`` sends the full BEV (transmission ratio 1).

    ``ego_candidate``: what the ego itself contributes to the fusion. ``bev``: its F_bev. ``col``: its
    own F_col = [Up(low); high], computed locally (nothing is sent), so that every term of eq. 11 lives
    in the same feature space, as its sum over the F_col of all N platforms reads. With the full BEV
    exchanged the two are the same.
    """

    enabled: bool = True
    window: int = 4
    num_heads: int = 4
    ego_candidate: str = "bev"


@dataclass
class HeadConfig:
    """CenterPoint-style detection head and its decoding."""

    head_channels: int = 64
    min_radius: int = 1
    gaussian_overlap: float = 0.1
    regression_weight: float = 0.25
    score_threshold: float = 0.1
    max_detections: int = 300


@dataclass
class ModelConfig:
    channels: int = 64
    bev: BevConfig = field(default_factory=BevConfig)
    encoder: EncoderConfig = field(default_factory=EncoderConfig)
    gbg: GbgConfig = field(default_factory=GbgConfig)
    hlfdc: HlfdcConfig = field(default_factory=HlfdcConfig)
    head: HeadConfig = field(default_factory=HeadConfig)
    classes: tuple[str, ...] = CLASSES


@dataclass
class TrainConfig:
    epochs: int = 20
    batch_size: int = 1
    lr: float = 2e-4
    weight_decay: float = 0.01
    warmup_steps: int = 100
    grad_clip: float = 35.0
    val_every_epochs: int = 1
    # Stop (and checkpoint) after this much training wall time; 0 means no limit.
    time_budget_minutes: float = 0.0
    num_workers: int = 0
    # Intra-op CPU threads for torch; 0 keeps torch's default (one per core).
    num_threads: int = 0
    log_every_steps: int = 10
    # On-the-wire dtype during training: "f32", or "int8"/"f16" with a straight-through gradient.
    wire_quant: str = "f32"


@dataclass
class RunConfig:
    name: str = "paper"
    seed: int = 0
    # Keyword arguments of rsdfm.data.DataConfig (image size, horizons, grid of the targets).
    data: dict[str, Any] = field(default_factory=dict)
    model: ModelConfig = field(default_factory=ModelConfig)
    train: TrainConfig = field(default_factory=TrainConfig)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def build_dataclass(cls: type, values: dict[str, Any], where: str) -> Any:
    """Instantiate dataclass ``cls`` from a mapping, recursing into nested dataclasses."""
    if not isinstance(values, dict):
        raise UsageError(f"config section {where or 'root'} must be a mapping, got {type(values).__name__}")
    hints = typing.get_type_hints(cls)
    known = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(values) - known)
    if unknown:
        raise UsageError(f"unknown config key(s) {', '.join(where + k for k in unknown)}")
    kwargs: dict[str, Any] = {}
    for name, value in values.items():
        hint = hints[name]
        if dataclasses.is_dataclass(hint):
            kwargs[name] = build_dataclass(hint, value, f"{where}{name}.")
        elif typing.get_origin(hint) is tuple:
            kwargs[name] = tuple(value)
        elif hint is float and isinstance(value, int):
            kwargs[name] = float(value)
        elif isinstance(hint, type) and not isinstance(hint, types.GenericAlias) and hint is not Any:
            if not isinstance(value, hint):
                raise UsageError(f"config key {where}{name} must be {hint.__name__}, got {value!r}")
            kwargs[name] = value
        else:
            kwargs[name] = value
    return cls(**kwargs)


def _merge(base: dict[str, Any], override: dict[str, Any]) -> dict[str, Any]:
    merged = dict(base)
    for key, value in override.items():
        if isinstance(value, dict) and isinstance(merged.get(key), dict) and key != "data":
            merged[key] = _merge(merged[key], value)
        elif isinstance(value, dict) and isinstance(merged.get(key), dict):
            merged[key] = {**merged[key], **value}
        else:
            merged[key] = value
    return merged


def read_yaml_config(
    name_or_path: str, directory: Path = CONFIG_DIR, seen: tuple[str, ...] = ()
) -> dict[str, Any]:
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
        raise UsageError(f"config {path} is not valid YAML: {exc}") from None
    if not isinstance(values, dict):
        raise UsageError(f"config {path} must be a mapping")
    base = values.pop("base", None)
    if base is not None:
        # A base is looked up beside the file first, then among the shipped configs.
        beside = path.parent / f"{base}.yaml"
        base_ref = str(beside) if beside.is_file() else str(base)
        values = _merge(read_yaml_config(base_ref, directory, (*seen, str(path.resolve()))), values)
    return values


def load_config(name_or_path: str) -> RunConfig:
    """The run config named ``name_or_path`` (a file in rsdfm/configs without suffix, or a YAML path)."""
    values = read_yaml_config(name_or_path)
    values.setdefault("name", Path(name_or_path).stem)
    return config_from_dict(values)


def config_from_dict(values: dict[str, Any]) -> RunConfig:
    """Rebuild a config from its ``to_dict()`` form (e.g. the copy saved in a checkpoint)."""
    config = build_dataclass(RunConfig, values, "")
    validate(config)
    return config


def validate(config: RunConfig) -> None:
    """Reject combinations that cannot work, with the key to change."""
    model = config.model
    if model.gbg.depth_bins not in ("relative", "height", "absolute"):
        raise UsageError(
            f"model.gbg.depth_bins must be relative, height or absolute, not {model.gbg.depth_bins!r}"
        )
    if model.channels % 2:
        raise UsageError(f"model.channels must be even (HLFDC sends C/2 + C/2), got {model.channels}")
    grid_cells = 2 * model.bev.half_extent / model.bev.resolution
    if abs(grid_cells - round(grid_cells)) > 1e-6:
        raise UsageError("model.bev.half_extent must be a multiple of resolution/2")
    if model.hlfdc.enabled:
        window = model.hlfdc.window
        if window < 1 or round(grid_cells) % window:
            raise UsageError(f"model.hlfdc.window={window} must divide the BEV size {round(grid_cells)}")
        if (model.channels // 2) % model.hlfdc.num_heads:
            raise UsageError("model.hlfdc.num_heads must divide model.channels / 2")
        if model.hlfdc.ego_candidate not in ("bev", "col"):
            raise UsageError(
                f"model.hlfdc.ego_candidate must be bev or col, not {model.hlfdc.ego_candidate!r}"
            )
    if config.train.wire_quant not in ("f32", "f16", "int8"):
        raise UsageError(f"train.wire_quant must be f32, f16 or int8, not {config.train.wire_quant!r}")
