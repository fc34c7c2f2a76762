"""V2VNet (Wang, Manivasagam, Liang, Yang, Zeng, Urtasun: "V2VNet: Vehicle-to-Vehicle Communication for
Joint Perception and Prediction", ECCV 2020) as a collaboration on RS-DFM's encoder, GBG and heads.

Faithful: a graph neural network over the UAVs of a frame. Each UAV's node state starts as its own
``F_bev`` (h⁰); in each of K rounds (:class:`V2VNetConfig`'s ``rounds``) every UAV broadcasts its full
state map ``full [C, Y, X]`` through the crate (one message per round: K × the bytes of one full map per
link), every receiver warps it into its frame, averages what its peers sent (mean aggregation, so the order of
the peers does not matter), and updates its state with a ConvGRU on ``[mean; h⁰]``. The output is
``φ_out([h^K; h⁰])``, as V2VNet reads out the final and the initial state.

Simplified: the paper's variational compression of the messages is not modelled (the full f32 map is
sent, as in OpenCOOD's V2VNet); the mask of each message's field of view is the warp's zeros outside
the sender's grid; K = 2 rounds by default (OpenCOOD's ``num_iteration``). Alone (messages withheld) the
mean over no peers is zeros and the K updates see only the ego's own state.
"""

from __future__ import annotations

from typing import Literal

import torch
from pydantic import Field
from torch import Tensor, nn

from rsdfm.baselines.links import stack_peers
from rsdfm.config import CollaborationConfig
from rsdfm.geometry import BevGrid
from rsdfm.models.collaboration import Collaboration
from rsdfm.models.exchange import CrateExchange


class ConvGru(nn.Module):
    """A convolutional GRU cell: ``(input [B, C_in, Y, X], state [B, C, Y, X])`` → the next state."""

    def __init__(self, input_channels: int, channels: int, kernel: int = 3) -> None:
        super().__init__()
        both = input_channels + channels
        self.gates = nn.Conv2d(both, 2 * channels, kernel, padding=kernel // 2)
        self.candidate = nn.Conv2d(both, channels, kernel, padding=kernel // 2)

    def forward(self, inputs: Tensor, state: Tensor) -> Tensor:
        update, reset = self.gates(torch.cat([inputs, state], dim=1)).sigmoid().chunk(2, dim=1)
        candidate = self.candidate(torch.cat([inputs, reset * state], dim=1)).tanh()
        return (1 - update) * state + update * candidate


class V2VNetConfig(CollaborationConfig):
    """``model.collaboration`` of V2VNet: ``rounds`` K of full-map exchange, each one message per UAV
    (OpenCOOD's ``num_iteration``: 2)."""

    method: Literal["v2vnet"] = "v2vnet"
    rounds: int = Field(2, ge=1)


class V2VNet(Collaboration):
    """V2VNet: K rounds of full-map message passing, mean aggregation, a ConvGRU node update."""

    def __init__(self, settings: V2VNetConfig, channels: int, grid: BevGrid) -> None:
        super().__init__(grid)
        self.rounds = settings.rounds
        self.update = ConvGru(2 * channels, channels)
        self.readout = nn.Conv2d(2 * channels, channels, 1)

    def aggregate(self, state: Tensor, ground_pose: Tensor, exchange: CrateExchange | None) -> Tensor:
        """One round's messages: every UAV's ``state [B·N, C, Y, X]`` sent to its peers; returns each
        ego's mean of what its peers sent, in its ground frame (zeros when withheld)."""
        if exchange is None:
            return torch.zeros_like(state)
        received = exchange({"full": state}, ground_pose, self.grid, self.window)
        return stack_peers(received, "full").mean(dim=1)

    def forward(self, bev: Tensor, ground_pose: Tensor, exchange: CrateExchange | None) -> Tensor:
        state = bev
        for _ in range(self.rounds):
            state = self.update(torch.cat([self.aggregate(state, ground_pose, exchange), bev], dim=1), state)
        return self.readout(torch.cat([state, bev], dim=1))
