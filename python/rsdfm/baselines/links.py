"""What the baselines share about peers: the messages an exchange returned, stacked per ego, and which
UAV sends to which when an ego picks some of its peers.

An exchange (:class:`~rsdfm.models.exchange.CrateExchange`) returns an :class:`Inbox` of one mapping
per peer *shift* s in 1..N − 1: row b·N + i of entry s − 1 came from UAV (i + s) mod N of frame b. The
baselines keep that order: column s − 1 of a ``[B·N, N − 1, …]`` tensor is peer shift s.
"""

from __future__ import annotations

import torch
from torch import Tensor

from rsdfm.models.exchange import Inbox


def stack_peers(received: Inbox, name: str) -> Tensor:
    """``[B·N, N − 1, …]``: tensor ``name`` of every peer's message, in shift order (zeros where none
    reached the ego)."""
    return torch.stack([message[name] for message in received.messages], dim=1)


def peer_links(chosen: Tensor, uavs: int) -> Tensor:
    """``[B, N, N]`` bool links ego → peer from ``chosen [B·N, N − 1]`` (column s − 1: peer shift s):
    ``[b, i, (i + s) mod N]`` is ``chosen[b·N + i, s − 1]``."""
    batch = chosen.shape[0] // uavs
    egos = torch.arange(uavs).view(uavs, 1)
    peers = (egos + torch.arange(1, uavs).view(1, -1)) % uavs  # [N, N − 1] UAV id of each shift
    links = torch.zeros(batch, uavs, uavs, dtype=torch.bool)
    links[:, egos, peers] = chosen.detach().bool().cpu().view(batch, uavs, uavs - 1)
    return links
