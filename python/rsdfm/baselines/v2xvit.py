"""V2X-ViT (Xu, Xiang, Tu, Xia, Yang, Ma: "V2X-ViT: Vehicle-to-Everything Cooperative Perception with
Vision Transformer", ECCV 2022) as a collaboration on RS-DFM's encoder, GBG and heads.

Faithful: one message per UAV per frame, its full BEV map ``full [C, Y, X]`` (optionally through
V2X-ViT's channel compressor: a convolution to C / r channels before sending and one back to C after
the warp, ``compression`` r of :class:`V2XViTConfig`), warped into each receiver's frame by the crate.
The ego stacks its own map and the received ones as agents and runs ``blocks`` (3) encoder
layers, each pre-norm and residual: per-cell multi-agent self-attention (every cell attends across the
agents' features at that cell), multi-scale window self-attention on every agent's map (one branch per
window size, 4/8/16 cells as V2X-ViT's MSwin, fused by split attention), then an MLP. The ego's map of
the last layer is F_fused.

Simplified: all agents are UAVs, so the heterogeneous (vehicle / infrastructure) weights of V2X-ViT's
HMSA are one set; there is no latency, so no delay-aware positional encoding; windows that do not
divide the grid are zero-padded (as Swin pads) instead of chosen to fit. Alone (messages withheld) the
only agent is the ego: the agent attention attends to itself.
"""

from __future__ import annotations

from typing import Literal

import torch
from pydantic import Field, field_validator
from torch import Tensor, nn

from rsdfm.config import CollaborationConfig, RunConfig
from rsdfm.geometry import BevGrid
from rsdfm.models.collaboration import BroadcastCollaboration


class V2XViTConfig(CollaborationConfig):
    """``model.collaboration`` of V2X-ViT.

    ``blocks``: encoder layers, each per-cell multi-agent attention then multi-scale window attention
    then an MLP; ``num_heads`` heads of each attention; ``windows``: the window sizes (cells) of the
    multi-scale branches; ``mlp_ratio``: hidden width of the MLP over the channels; ``compression``: the
    sender divides the channels by this before sending (V2X-ViT's channel compressor; 1: none).
    """

    method: Literal["v2xvit"] = "v2xvit"
    blocks: int = Field(3, ge=1)
    num_heads: int = Field(4, ge=1)
    windows: tuple[int, ...] = Field((4, 8, 16), min_length=1)
    mlp_ratio: float = Field(2.0, gt=0)
    compression: int = Field(1, ge=1)

    @field_validator("windows")
    @classmethod
    def _positive_windows(cls, windows: tuple[int, ...]) -> tuple[int, ...]:
        if min(windows) < 1:
            raise ValueError(f"window sizes must be ≥ 1, got {list(windows)}")
        return windows

    def check(self, run: RunConfig) -> None:
        channels = run.model.channels
        if channels % self.num_heads:
            raise ValueError(
                f"model.collaboration.num_heads={self.num_heads} must divide channels = {channels}"
            )
        if channels % self.compression:
            raise ValueError(
                f"model.collaboration.compression={self.compression} must divide channels = {channels}"
            )


class SelfAttention(nn.Module):
    """Multi-head self-attention within each group of tokens: ``[G, L, C]`` → ``[G, L, C]``."""

    def __init__(self, channels: int, num_heads: int) -> None:
        super().__init__()
        self.num_heads = num_heads
        self.qkv = nn.Linear(channels, 3 * channels)
        self.out = nn.Linear(channels, channels)

    def forward(self, tokens: Tensor, present: Tensor | None = None) -> Tensor:
        """``present [G, L]`` bool: the tokens that may be attended to (None: all)."""
        groups, length, channels = tokens.shape
        shape = (groups, length, 3, self.num_heads, channels // self.num_heads)
        q, k, v = self.qkv(tokens).view(shape).permute(2, 0, 3, 1, 4)
        mask = None if present is None else present[:, None, None, :]
        attended = nn.functional.scaled_dot_product_attention(q, k, v, attn_mask=mask)
        return self.out(attended.transpose(1, 2).reshape(groups, length, channels))


class WindowAttention(nn.Module):
    """Self-attention within non-overlapping ``window × window`` windows of maps ``[M, Y, X, C]``
    (channels last); a grid the window does not divide is zero-padded, then cropped back."""

    def __init__(self, channels: int, num_heads: int, window: int) -> None:
        super().__init__()
        self.window = window
        self.attention = SelfAttention(channels, num_heads)

    def forward(self, maps: Tensor) -> Tensor:
        count, rows, cols, channels = maps.shape
        w = self.window
        padded = nn.functional.pad(maps, (0, 0, 0, -cols % w, 0, -rows % w))
        rows_w, cols_w = padded.shape[1] // w, padded.shape[2] // w
        windows = padded.view(count, rows_w, w, cols_w, w, channels).transpose(2, 3)
        attended = self.attention(windows.reshape(-1, w * w, channels))
        merged = attended.view(count, rows_w, cols_w, w, w, channels).transpose(2, 3)
        return merged.reshape(count, rows_w * w, cols_w * w, channels)[:, :rows, :cols]


class MultiScaleWindowAttention(nn.Module):
    """V2X-ViT's MSwin: a window attention per window size over ``[M, Y, X, C]``, the branches fused
    per map and channel by split attention (softmax over branches of an MLP of their pooled sum)."""

    def __init__(self, channels: int, num_heads: int, windows: tuple[int, ...]) -> None:
        super().__init__()
        self.branches = nn.ModuleList(WindowAttention(channels, num_heads, w) for w in windows)
        self.select = nn.Sequential(
            nn.Linear(channels, channels), nn.GELU(), nn.Linear(channels, channels * len(windows))
        )

    def forward(self, maps: Tensor) -> Tensor:
        branches = torch.stack([branch(maps) for branch in self.branches], dim=1)  # [M, S, Y, X, C]
        summary = branches.sum(dim=1).mean(dim=(1, 2))  # [M, C]
        weights = self.select(summary).view(len(maps), len(self.branches), 1, 1, -1).softmax(dim=1)
        return (weights * branches).sum(dim=1)


class EncoderLayer(nn.Module):
    """One V2X-ViT layer on agents' maps ``[E, A, Y, X, C]`` (ego first, channels last); an agent whose
    message did not arrive (``present [E, A]`` False) is attended to by no cell."""

    def __init__(self, channels: int, config: V2XViTConfig) -> None:
        super().__init__()
        hidden = round(channels * config.mlp_ratio)
        self.agent_norm = nn.LayerNorm(channels)
        self.agent_attention = SelfAttention(channels, config.num_heads)
        self.window_norm = nn.LayerNorm(channels)
        self.window_attention = MultiScaleWindowAttention(channels, config.num_heads, config.windows)
        self.mlp_norm = nn.LayerNorm(channels)
        self.mlp = nn.Sequential(nn.Linear(channels, hidden), nn.GELU(), nn.Linear(hidden, channels))

    def forward(self, agents: Tensor, present: Tensor | None = None) -> Tensor:
        egos, count, rows, cols, channels = agents.shape
        cells = self.agent_norm(agents).permute(0, 2, 3, 1, 4).reshape(-1, count, channels)
        present_per_cell = None if present is None else present.repeat_interleave(rows * cols, dim=0)
        across = self.agent_attention(cells, present_per_cell).view(egos, rows, cols, count, channels)
        across = across.permute(0, 3, 1, 2, 4)
        agents = agents + across
        maps = self.window_norm(agents).reshape(-1, rows, cols, channels)
        agents = agents + self.window_attention(maps).view_as(agents)
        return agents + self.mlp(self.mlp_norm(agents))


class V2XViT(BroadcastCollaboration):
    """V2X-ViT: full maps (optionally channel-compressed), fused by the multi-agent transformer."""

    def __init__(self, settings: V2XViTConfig, channels: int, grid: BevGrid) -> None:
        super().__init__(grid)
        sent = channels // settings.compression
        self.compressor = _conv_bn_relu(channels, sent) if settings.compression > 1 else nn.Identity()
        self.decompressor = _conv_bn_relu(sent, channels) if settings.compression > 1 else nn.Identity()
        self.layers = nn.ModuleList(EncoderLayer(channels, settings) for _ in range(settings.blocks))

    def compress(self, bev: Tensor) -> dict[str, Tensor]:
        """``F_bev [B, C, Y, X]`` → ``full [B, C / r, Y, X]``, the (compressed) map every peer gets."""
        return {"full": self.compressor(bev)}

    def fuse(
        self,
        bev_ego: Tensor,
        received: list[dict[str, Tensor]],
        own: dict[str, Tensor] | None = None,
        arrived: Tensor | None = None,
    ) -> Tensor:
        maps = [bev_ego, *(self.decompressor(message["full"]) for message in received)]
        agents = torch.stack(maps, dim=1).permute(0, 1, 3, 4, 2)  # [E, A, Y, X, C]
        present = None if arrived is None else torch.cat([arrived.new_ones(len(arrived), 1), arrived], dim=1)
        for layer in self.layers:
            agents = layer(agents, present)
        return agents[:, 0].permute(0, 3, 1, 2).contiguous()


def _conv_bn_relu(in_channels: int, out_channels: int) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(in_channels, out_channels, 3, padding=1, bias=False),
        nn.BatchNorm2d(out_channels),
        nn.ReLU(inplace=True),
    )
