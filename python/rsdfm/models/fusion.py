"""Pixel-wise weighted fusion of the ego BEV with its peers' collaborative features (paper eqs. 10–11)."""

from __future__ import annotations

import torch
from torch import Tensor, nn


class PixelWeightedFusion(nn.Module):
    """``F_fused = Σ_j W_j F_j`` over the ego and every peer whose message arrived.

    Candidates are the ego's own features first (its ``F_bev`` or its own ``F_col``, never transmitted)
    and then each peer's ``F_col,j``, all ``[B, C, Y, X]`` in the ego's ground frame. φ_conv scores each
    candidate from ``[F_bev; F_j]``, guided by the ego's ``F_bev``.

    Eq. 10 divides φ_j by Σφ, which is only well-defined for positive scores with a positive sum. We
    make φ = exp(logit), i.e. a softmax over agents per pixel: every weight is in (0, 1), they sum to 1,
    and the ego term is always present, so the denominator never vanishes (computed with the max
    subtracted, so it cannot overflow either). With no peers the ego weight is exactly 1 and the
    fusion returns the ego's candidate unchanged: the no-collaboration model is the same network with the
    messages withheld.
    """

    def __init__(self, channels: int) -> None:
        super().__init__()
        hidden = channels // 2
        # The first convolution of φ over the concatenation [F_bev; F_j] is the sum of one convolution of
        # F_bev and one of F_j: the ego half is computed once per ego instead of once per candidate.
        self.ego_conv = nn.Conv2d(channels, hidden, 3, padding=1, bias=False)
        self.candidate_conv = nn.Conv2d(channels, hidden, 3, padding=1, bias=False)
        self.score = nn.Sequential(nn.BatchNorm2d(hidden), nn.ReLU(inplace=True), nn.Conv2d(hidden, 1, 1))

    def weights(self, bev_ego: Tensor, candidates: list[Tensor], present: Tensor | None = None) -> Tensor:
        """``[B, len(candidates), Y, X]`` per-pixel weights of the candidates (index 0: the ego's own).

        ``present [B, len(candidates)]`` bool marks which candidates each batch item has (None: all); an
        absent one gets weight exactly 0, so the others' weights are those of a fusion without it. The
        ego's own candidate must be present.
        """
        ego_term = self.ego_conv(bev_ego)
        logits = torch.cat([self.score(ego_term + self.candidate_conv(f)) for f in candidates], dim=1)
        if present is not None:
            logits = logits.masked_fill(~present[:, :, None, None], float("-inf"))
        return logits.softmax(dim=1)

    def forward(self, bev_ego: Tensor, candidates: list[Tensor], present: Tensor | None = None) -> Tensor:
        """``F_bev_ego`` guides; ``candidates`` are the ego's own features, then the peers' ``F_col``;
        ``present`` as in :meth:`weights` (a batch whose egos received different peers)."""
        if len(candidates) == 1:
            return candidates[0]
        weights = self.weights(bev_ego, candidates, present)
        stacked = torch.stack(candidates, dim=1)  # [B, N, C, Y, X]
        return (weights[:, :, None] * stacked).sum(dim=1)
