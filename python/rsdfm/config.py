"""Run configuration: one typed tree per run, loaded from YAML and saved into every checkpoint.

A run config has five sections: ``grid`` (the BEV grid, shared by the model and the dataset), ``data``
(temporal horizons, target classes), ``model``, ``train``, plus ``name`` and ``seed``. Every section is a
frozen :class:`~rsdfm.config_base.Section` that rejects unknown keys, so a typo cannot silently fall back
to a default.

A config file may name another with ``base: NAME`` and override only what differs; the tree is merged
key by key. Names resolve beside the file first, then to ``python/rsdfm/configs/NAME.yaml``; anything
with a suffix is read as a path. Command-line overrides (``train.lr=1e-3``) apply on top:

    load_config("cpu", overrides=("train.lr=1e-3", "model.hlfdc.window=8"))

A checkpoint keeps :meth:`RunConfig.to_dict`; :func:`config_from_dict` reads it back, including the
saved form of earlier schema versions.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any, Literal, Self

from pydantic import Field, field_validator, model_validator

from rsdfm.config_base import Section, apply_overrides, read_yaml, validate
from rsdfm.data.config import CLASSES, DataConfig, GridConfig, Task
from rsdfm.errors import UsageError

CONFIG_DIR = Path(__file__).parent / "configs"
SCHEMA_VERSION = 2
WireQuant = Literal["f32", "f16", "int8"]


class EncoderConfig(Section):
    """timm Swin backbone (no pretrained weights) and the neck that brings stages to one stride."""

    image_height: int = Field(256, gt=0)
    image_width: int = Field(704, gt=0)
    embed_dim: int = Field(96, gt=0)
    depths: tuple[int, ...] = (2, 2, 6, 2)
    num_heads: tuple[int, ...] = (3, 6, 12, 24)
    window_size: int = Field(7, gt=0)
    drop_path: float = Field(0.1, ge=0, lt=1)
    # Stage indices fused by the neck; the first one sets the feature stride (stage k has stride 4·2^k).
    neck_stages: tuple[int, ...] = (1, 2)
    neck_channels: int = Field(128, gt=0)

    @property
    def image_size(self) -> tuple[int, int]:
        """``(W, H)`` of the images the encoder takes (the dataset resizes and crops to it)."""
        return self.image_width, self.image_height


class GbgConfig(Section):
    """Depth distribution of the view transform.

    ``relative``: bins in (0, 1) scaled by the ground-plane bound D(u, v) (the paper's GBG);
    ``height``: bins uniform in height above ground in [grid.z_min, grid.z_max] (the DHD variant);
    ``absolute``: bins uniform in metric depth in [min_depth, max_depth] (plain LSS).
    """

    depth_bins: Literal["relative", "height", "absolute"] = "relative"
    num_bins: int = Field(100, gt=0)
    min_depth: float = Field(1.0, gt=0)
    max_depth: float = Field(250.0, gt=0)

    @model_validator(mode="after")
    def _depth_range(self) -> Self:
        if self.max_depth <= self.min_depth:
            raise ValueError("max_depth must be above min_depth")
        return self


class HlfdcConfig(Section):
    """High/low-frequency decoupled exchange. ``enabled: false`` sends the full BEV (transmission ratio 1).

    ``ego_candidate``: what the ego itself contributes to the fusion. ``bev``: its F_bev. ``col``: its
    own F_col = [Up(low); high], computed locally (nothing is sent), so that every term of eq. 11 lives
    in the same feature space, as its sum over the F_col of all N platforms reads. With the full BEV
    exchanged the two are the same.
    """

    enabled: bool = True
    window: int = Field(4, ge=1)
    num_heads: int = Field(4, ge=1)
    ego_candidate: Literal["bev", "col"] = "bev"


class HeadConfig(Section):
    """CenterPoint-style detection head, its loss and its decoding.

    ``score_threshold``: detections kept when decoding, for evaluation and in sessions; low, so that the
    precision/recall curve reaches low-score detections. ``display_score_threshold``: the detections
    drawn in figures and Foxglove views.
    """

    head_channels: int = Field(64, gt=0)
    min_radius: int = Field(1, ge=0)
    gaussian_overlap: float = Field(0.1, gt=0, lt=1)
    regression_weight: float = Field(0.25, ge=0)
    score_threshold: float = Field(0.05, ge=0, lt=1)
    display_score_threshold: float = Field(0.3, ge=0, lt=1)
    max_detections: int = Field(300, gt=0)


class InstanceHeadConfig(Section):
    """FIERY's instance segmentation head (task ``seg``, :class:`~rsdfm.models.heads.InstanceHead`): its
    arguments but the classes, which are ``data.segmentation_classes``.

    ``class_weights``: cross-entropy weight per class, background first (one more than the segmentation
    classes; None: FIERY's 1 for the background, 2 for each class). ``segmentation_weight``,
    ``centerness_weight``, ``offset_weight``: the weights of the head's three loss terms.
    ``centre_threshold``, ``nms_kernel``, ``max_instances``: decoding (FIERY: 0.1, 3, 100).
    """

    hidden: int = Field(64, gt=0)
    class_weights: tuple[float, ...] | None = None
    top_k_ratio: float = Field(0.25, gt=0, le=1)
    segmentation_weight: float = Field(1.0, ge=0)
    centerness_weight: float = Field(10.0, ge=0)
    offset_weight: float = Field(0.2, ge=0)
    centre_threshold: float = Field(0.1, ge=0, lt=1)
    nms_kernel: int = Field(3, ge=1)
    max_instances: int = Field(100, gt=0)

    @field_validator("nms_kernel")
    @classmethod
    def _odd_kernel(cls, kernel: int) -> int:
        if kernel % 2 == 0:
            raise ValueError(f"must be odd (a window centred on its cell), got {kernel}")
        return kernel


class PredictionHeadConfig(Section):
    """PowerBEV's prediction head (task ``pred``, :class:`~rsdfm.models.heads.PredictionHead`): its
    arguments but the horizons, which are ``data.past_frames`` and ``data.future_frames``.

    ``hidden``, ``depth``: width of the full-resolution stage and number of stride-2 stages of each of its
    two branches. ``class_weights``: (background, foreground) cross-entropy weights (None: 1, 2).
    ``future_discount``: frame t's losses count ``future_discount^t``. ``segmentation_weight``,
    ``flow_weight``: the weights of its two loss terms.
    """

    hidden: int = Field(32, gt=0)
    depth: int = Field(2, ge=0)
    class_weights: tuple[float, float] | None = None
    top_k_ratio: float = Field(0.25, gt=0, le=1)
    future_discount: float = Field(0.95, gt=0, le=1)
    segmentation_weight: float = Field(1.0, ge=0)
    flow_weight: float = Field(0.2, ge=0)
    flow_norm: Literal["l1", "smooth_l1"] = "smooth_l1"


class V2VNetConfig(Section):
    """V2VNet's message passing (``collaboration: v2vnet``, :mod:`rsdfm.baselines.v2vnet`): ``rounds``
    K of full-map exchange, each one message per UAV (OpenCOOD's ``num_iteration``: 2)."""

    rounds: int = Field(2, ge=1)


class V2XViTConfig(Section):
    """V2X-ViT's fusion transformer (``collaboration: v2xvit``, :mod:`rsdfm.baselines.v2xvit`).

    ``blocks``: encoder layers, each per-cell multi-agent attention then multi-scale window attention
    then an MLP; ``num_heads`` heads of each attention; ``windows``: the window sizes (cells) of the
    multi-scale branches; ``mlp_ratio``: hidden width of the MLP over ``channels``; ``compression``: the
    sender divides the channels by this before sending (V2X-ViT's channel compressor; 1: none);
    ``window_heads``: the heads of each window branch, one per window (V2X-ViT's ``[16, 8, 4]`` for
    4/8/16; None: ``num_heads`` each).
    """

    blocks: int = Field(3, ge=1)
    num_heads: int = Field(4, ge=1)
    windows: tuple[int, ...] = Field((4, 8, 16), min_length=1)
    window_heads: tuple[int, ...] | None = None
    mlp_ratio: float = Field(2.0, gt=0)
    compression: int = Field(1, ge=1)

    @field_validator("windows")
    @classmethod
    def _positive_windows(cls, windows: tuple[int, ...]) -> tuple[int, ...]:
        if min(windows) < 1:
            raise ValueError(f"window sizes must be ≥ 1, got {list(windows)}")
        return windows


class HandshakeConfig(Section):
    """The query/key handshake of Who2com (``collaboration: who2com``, :mod:`rsdfm.baselines.who2com`):
    the sizes of the query vector every UAV broadcasts and of the key every UAV answers with (the
    originals' 32 and 1024)."""

    query_size: int = Field(32, gt=0)
    key_size: int = Field(1024, gt=0)


class When2comConfig(HandshakeConfig):
    """When2com's handshake (``collaboration: when2com``, :mod:`rsdfm.baselines.when2com`), and the
    ``threshold`` an attention weight must pass, at evaluation, for its peer's map to be requested
    (the original's activated inference: 0.2)."""

    threshold: float = Field(0.2, ge=0, lt=1)


class Where2commConfig(Section):
    """Where2comm's spatial confidence (``collaboration: where2comm``, :mod:`rsdfm.baselines.where2comm`).

    Each UAV sends the cells of its BEV whose confidence (the detection heatmap of its own features, max
    over classes after the sigmoid, smoothed when ``smooth`` by Where2comm's ``kernel`` × ``kernel``
    Gaussian of σ ``sigma`` cells) is above ``threshold``, in training and evaluation alike (its
    OpenCOOD code's ``thre``: 0.01; 0 sends every cell, above the kernel's sum none).

    ``target_rate``: when set, the threshold is calibrated on the training data instead: the running
    (1 − ``target_rate``)-quantile of the senders' confidences over the training batches (a mean over
    the first 1 / ``calibration_momentum`` batches, then an exponential average by it), saved with the
    model and used at evaluation; ``threshold`` is then only its starting value. An anchor head's 0.01
    means nothing to a CenterPoint heatmap whose prior is 0.1 (every cell passes it).
    """

    threshold: float = Field(0.01, ge=0)
    target_rate: float | None = Field(None, gt=0, le=1)
    calibration_momentum: float = Field(0.1, gt=0, le=1)
    smooth: bool = True
    kernel: int = Field(5, ge=1)
    sigma: float = Field(1.0, gt=0)

    @field_validator("kernel")
    @classmethod
    def _odd_kernel(cls, kernel: int) -> int:
        if kernel % 2 == 0:
            raise ValueError(f"must be odd (the smoothed map keeps the grid), got {kernel}")
        return kernel


#: What a model's UAVs send, how, and how they fuse it: RS-DFM's own HLFDC exchange and pixel-weighted
#: fusion, or a baseline of :mod:`rsdfm.baselines` on the same encoder, GBG and heads.
Collaboration = Literal["rsdfm", "v2vnet", "v2xvit", "when2com", "who2com", "where2comm", "early"]


class ModelConfig(Section):
    """The network. ``tasks``: the heads it carries, is trained and evaluated on (``det``: detection,
    always; ``seg``: instance segmentation; ``pred``: prediction, which needs ``seg`` for the present
    instances it carries into the future); the dataset builds the targets of these tasks only. ``head``,
    ``seg``, ``pred``: the settings of each task's head (a disabled task's section is unused).

    ``collaboration``: how the UAVs collaborate (:data:`Collaboration`); ``hlfdc`` configures RS-DFM's
    own, ``v2vnet``, ``v2xvit``, ``when2com``, ``who2com`` and ``where2comm`` the baselines' (each unused
    unless chosen; ``early``, which sends the camera images, has no settings).
    """

    channels: int = Field(64, gt=0)
    tasks: tuple[Task, ...] = ("det",)
    collaboration: Collaboration = "rsdfm"
    encoder: EncoderConfig = EncoderConfig()
    gbg: GbgConfig = GbgConfig()
    hlfdc: HlfdcConfig = HlfdcConfig()
    v2vnet: V2VNetConfig = V2VNetConfig()
    v2xvit: V2XViTConfig = V2XViTConfig()
    when2com: When2comConfig = When2comConfig()
    who2com: HandshakeConfig = HandshakeConfig()
    where2comm: Where2commConfig = Where2commConfig()
    head: HeadConfig = HeadConfig()
    seg: InstanceHeadConfig = InstanceHeadConfig()
    pred: PredictionHeadConfig = PredictionHeadConfig()

    @field_validator("channels")
    @classmethod
    def _even_channels(cls, channels: int) -> int:
        if channels % 2:
            raise ValueError(f"must be even (HLFDC sends C/2 + C/2), got {channels}")
        return channels

    @field_validator("tasks")
    @classmethod
    def _tasks(cls, tasks: tuple[Task, ...]) -> tuple[Task, ...]:
        if len(set(tasks)) != len(tasks):
            raise ValueError(f"names a task twice: {list(tasks)}")
        if "det" not in tasks:
            raise ValueError(f"must include det (the detection head is always built), got {list(tasks)}")
        if "pred" in tasks and "seg" not in tasks:
            raise ValueError(f"has pred, which needs seg (its present instances), got {list(tasks)}")
        return tasks

    @model_validator(mode="after")
    def _hlfdc_heads(self) -> Self:
        if self.hlfdc.enabled and (self.channels // 2) % self.hlfdc.num_heads:
            raise ValueError(
                f"hlfdc.num_heads={self.hlfdc.num_heads} must divide channels / 2 = {self.channels // 2}"
            )
        return self

    @model_validator(mode="after")
    def _v2xvit_widths(self) -> Self:
        if self.collaboration != "v2xvit":
            return self
        vit = self.v2xvit
        if self.channels % vit.num_heads:
            raise ValueError(f"v2xvit.num_heads={vit.num_heads} must divide channels = {self.channels}")
        if self.channels % vit.compression:
            raise ValueError(f"v2xvit.compression={vit.compression} must divide channels = {self.channels}")
        heads = vit.window_heads
        if heads is not None and (len(heads) != len(vit.windows) or any(self.channels % h for h in heads)):
            raise ValueError(
                f"v2xvit.window_heads={list(heads)} must give one count per window ({len(vit.windows)}), "
                f"each dividing channels = {self.channels}"
            )
        return self


class TaskWeights(Section):
    """Weights of each task's loss in the training loss (tasks the model does not have are ignored)."""

    det: float = Field(1.0, ge=0)
    seg: float = Field(1.0, ge=0)
    pred: float = Field(1.0, ge=0)


class TrainConfig(Section):
    """Optimiser, schedule, budget and logging of ``rsdfm train``."""

    epochs: int = Field(20, ge=1)
    batch_size: int = Field(1, ge=1)
    lr: float = Field(2e-4, gt=0)
    weight_decay: float = Field(0.01, ge=0)
    warmup_steps: int = Field(100, ge=0)
    grad_clip: float = Field(35.0, gt=0)
    val_every_epochs: int = Field(1, ge=1)
    # Stop (and checkpoint) after this much training wall time; 0 means no limit.
    time_budget_minutes: float = Field(0.0, ge=0)
    # Stop after this many optimiser steps (None: after `epochs`); the schedule decays over them.
    max_steps: int | None = Field(None, ge=1)
    # Validate on at most this many val batches (None: the whole split).
    val_max_batches: int | None = Field(None, ge=1)
    # Each ego fuses its peers' messages in training (False: every UAV learns alone, OpenCOOD's
    # "no fusion" model; eval still reports both modes).
    collaborative: bool = True
    num_workers: int = Field(0, ge=0)
    # Intra-op CPU threads for torch; 0 keeps torch's default (one per core).
    num_threads: int = Field(0, ge=0)
    log_every_steps: int = Field(10, ge=1)
    # Also write checkpoints/last.pt every this many steps (0: only at the end of each epoch), so that a
    # run stopped from outside loses at most that much work; `--resume` continues from it exactly.
    checkpoint_every_steps: int = Field(200, ge=0)
    # On-the-wire dtype during training: "f32", or "int8"/"f16" with a straight-through gradient.
    wire_quant: WireQuant = "f32"
    # Arithmetic of the training forward pass: "fp32", or "bf16" (autocast: convolutions and matmuls in
    # bfloat16, on AMX / AVX-512-BF16 CPUs and GPUs; weights, optimiser, losses, BEV pooling and the
    # crate's warp stay float32). Evaluation and sessions always run float32.
    precision: Literal["fp32", "bf16"] = "fp32"
    # The training loss is the sum over the model's tasks of weight × that head's loss.
    task_weights: TaskWeights = TaskWeights()


class RunConfig(Section):
    """One run: the BEV grid, the data, the model and its training. ``schema_version`` numbers the layout
    of this tree; :func:`config_from_dict` upgrades the saved form of an older one."""

    schema_version: Literal[2] = SCHEMA_VERSION
    name: str = "paper"
    seed: int = 0
    grid: GridConfig = GridConfig()
    data: DataConfig = DataConfig()
    model: ModelConfig = ModelConfig()
    train: TrainConfig = TrainConfig()

    @model_validator(mode="after")
    def _sections_agree(self) -> Self:
        cells = round(2 * self.grid.half_extent / self.grid.resolution)
        window = self.model.hlfdc.window
        if self.model.hlfdc.enabled and window > cells:
            raise ValueError(f"model.hlfdc.window={window} is larger than the BEV ({cells} cells a side)")
        if "pred" in self.model.tasks and self.data.future_frames == 0:
            raise ValueError("model.tasks has pred, which needs data.future_frames ≥ 1")
        weights = self.model.seg.class_weights
        classes = len(self.data.segmentation_classes)
        if weights is not None and len(weights) != classes + 1:
            raise ValueError(
                f"model.seg.class_weights needs {classes + 1} values (background, then each of "
                f"data.segmentation_classes), got {list(weights)}"
            )
        return self


def load_config(name_or_path: str, overrides: Sequence[str] = ()) -> RunConfig:
    """The run config named ``name_or_path`` (a file in rsdfm/configs without suffix, or a YAML path),
    with ``KEY=VALUE`` overrides applied (values read as YAML: ``train.lr=1e-3``,
    ``model.encoder.depths=[2, 2, 4]``). Any unknown key or bad value is a one-line UsageError."""
    values = apply_overrides(read_yaml(name_or_path, CONFIG_DIR), overrides)
    values.setdefault("name", Path(name_or_path).stem)
    return validate(RunConfig, values)


def config_from_dict(values: dict[str, Any]) -> RunConfig:
    """Rebuild a config from its :meth:`~RunConfig.to_dict` form (e.g. the copy saved in a checkpoint),
    upgrading the saved form of an earlier schema version."""
    if not isinstance(values, dict):
        raise UsageError(f"a saved config must be a mapping, got {type(values).__name__}")
    if "schema_version" not in values:
        values = upgrade_from_v1(values)
    return validate(RunConfig, values)


def upgrade_from_v1(values: dict[str, Any]) -> dict[str, Any]:
    """A schema-1 config (checkpoints before schema versions, e.g. the shipped ``rsdfm-cpu.pt``) in the
    current form, meaning the same run.

    Schema 1 kept the grid in ``model.bev``, listed ``model.classes`` (always CLASSES), decoded with
    fixed thresholds: 0.05 for evaluation and sessions, 0.3 for display (its ``head.score_threshold``
    applied only to timing runs), and had the detection head alone (``tasks: [det]``).
    """
    model = dict(values.get("model", {}))
    classes = tuple(model.pop("classes", CLASSES))
    if classes != CLASSES:
        raise UsageError(f"saved config model.classes {list(classes)} differ from {list(CLASSES)}")
    grid = model.pop("bev", {})
    head = {**model.get("head", {}), "score_threshold": 0.05, "display_score_threshold": 0.3}
    return {
        **values,
        "schema_version": SCHEMA_VERSION,
        "grid": grid,
        "model": {**model, "tasks": ["det"], "head": head},
    }
