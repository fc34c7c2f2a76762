"""The query/key handshake of Who2com and When2com (Liu et al., ICRA 2020 and CVPR 2020), through the crate.

Every UAV squeezes its own ``F_bev`` into a small *query* (what it needs) and a *key* (what it has),
both vectors in no frame. One frame of the handshake, every UAV an ego in turn:

1. each UAV broadcasts its ``query [Dq, 1, 1]`` (a message of one unwarped tensor);
2. each UAV answers with its ``key [Dk, 1, 1]`` (the same key to every asking peer: one message per link);
3. each ego scores every agent by the originals' general attention ``k_j · W q_i`` (its own key too);
4. each ego sends a ``request [1, 1, 1]`` message to each peer whose map it wants (the link is the request);
5. each requested peer sends its ``full [C, Y, X]`` BEV to that ego only, warped there by the crate.

Every step is an encoded message on its link, so the handshake is charged like the maps. Which peers an
ego requests is the method's (:mod:`rsdfm.baselines.when2com`, :mod:`rsdfm.baselines.who2com`).

At our scale: the originals' query and key generators are MLPs on a flattened 16 × 16 (or 32 × 32)
feature map; ours pool ``F_bev`` (two stride-2 convolutions, then an adaptive 4 × 4 average) before
the same kind of MLP, so that they work on any BEV grid. Query 32 and key 1024 floats by default, as
the originals'; no attention scaling, as their code.
"""

from __future__ import annotations

import torch
from pydantic import Field
from torch import Tensor, nn

from rsdfm.baselines.links import peer_links, stack_peers
from rsdfm.config import CollaborationConfig
from rsdfm.geometry import BevGrid
from rsdfm.models.exchange import CrateExchange

POOLED = 4  # side of the pooled map the query and key are read from
HIDDEN = 128  # width of the query and key MLPs


class HandshakeConfig(CollaborationConfig):
    """The settings a handshake method (Who2com, When2com) starts from: the sizes of the query vector
    every UAV broadcasts and of the key every UAV answers with (the originals' 32 and 1024)."""

    query_size: int = Field(32, gt=0)
    key_size: int = Field(1024, gt=0)


def as_map(vectors: Tensor) -> Tensor:
    """``[B, D]`` vectors as the ``[B, D, 1, 1]`` tensors the codec's bindings encode (``[C, Y, X]``
    each: D channels of one cell; the wire format itself would take ``[D]``)."""
    return vectors[:, :, None, None]


class QueryKeyGenerator(nn.Module):
    """``F_bev [B, C, Y, X]`` → ``query [B, Dq]`` and ``key [B, Dk]`` from one shared trunk."""

    def __init__(self, channels: int, config: HandshakeConfig) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        for _ in range(2):
            layers += [nn.Conv2d(channels, channels, 3, stride=2, padding=1), nn.BatchNorm2d(channels)]
            layers.append(nn.ReLU(inplace=True))
        self.trunk = nn.Sequential(*layers, nn.AdaptiveAvgPool2d(POOLED), nn.Flatten())
        features = channels * POOLED * POOLED
        self.query = _mlp(features, config.query_size)
        self.key = _mlp(features, config.key_size)

    def forward(self, bev: Tensor) -> tuple[Tensor, Tensor]:
        trunk = self.trunk(bev)
        return self.query(trunk), self.key(trunk)


class Handshake(nn.Module):
    """Steps 1–3 (:meth:`forward`: the agents' matching scores) and 4–5 (:meth:`request_maps`)."""

    def __init__(self, channels: int, config: HandshakeConfig, grid: BevGrid) -> None:
        super().__init__()
        self.grid = grid
        self.generator = QueryKeyGenerator(channels, config)
        self.match = nn.Linear(config.query_size, config.key_size)  # W of the general attention

    def forward(self, bev: Tensor, ground_pose: Tensor, exchange: CrateExchange) -> Tensor:
        """``F_bev [B·N, C, Y, X]`` of B frames of N UAVs → ``[B·N, N]`` matching logits of each ego:
        column 0 its own key, column s that of peer shift s (UAV (i + s) mod N), each ``k_j · W q_i``."""
        query, key = self.generator(bev)
        exchange({"query": as_map(query)}, ground_pose, self.grid, 1, warp=False)  # the peers' cue to answer
        answers = exchange({"key": as_map(key)}, ground_pose, self.grid, 1, warp=False)
        keys = torch.cat([key[:, None], stack_peers(answers, "key").flatten(2)], dim=1)  # [B·N, N, Dk]
        return torch.einsum("ead,ed->ea", keys, self.match(query))

    def request_maps(
        self, bev: Tensor, ground_pose: Tensor, exchange: CrateExchange, requested: Tensor
    ) -> Tensor:
        """Each ego asks the peers it ``requested [B·N, N − 1]`` (bool, shift order) for their maps;
        returns ``[B·N, N − 1, C, Y, X]``, the requested peers' ``F_bev`` in each ego's ground frame,
        zeros from the others (which send nothing)."""
        uavs = ground_pose.shape[1]
        asks = peer_links(requested, uavs)  # [B, N, N]: ego i asks UAV j
        flag = {"request": bev.new_ones(len(bev), 1, 1, 1)}
        exchange(flag, ground_pose, self.grid, 1, receivers=asks, warp=False)
        received = exchange({"full": bev}, ground_pose, self.grid, 1, receivers=asks.transpose(1, 2))
        return stack_peers(received, "full")


def _mlp(features: int, size: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(features, HIDDEN), nn.ReLU(inplace=True), nn.Linear(HIDDEN, size))
