"""Pixel-wise weighted fusion of the ego BEV with its peers' collaborative features (paper eqs. 10–11)."""

from __future__ import annotations

import torch
from torch import Tensor, nn


class PixelWeightedFusion(nn.Module):
    """``F_fused = Σ_j W_j F_j`` over the ego and every peer whose message arrived.

    Candidates are the ego's own ``F_bev`` (never transmitted) and each peer's ``F_col,j``, all
    ``[B, C, Y, X]`` in the ego's ground frame. φ_conv scores each candidate from ``[F_bev; F_j]``.

    Eq. 10 divides φ_j by Σφ, which is only well-defined for positive scores with a positive sum. We
    make φ = exp(logit), i.e. a softmax over agents per pixel: every weight is in (0, 1), they sum to 1,
    and the ego term is always present, so the denominator never vanishes (computed with the max
    subtracted, so it cannot overflow either). With no peers the ego weight is exactly 1 and the
    fusion returns ``F_bev`` unchanged: the no-collaboration model is the same network with the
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

    def weights(self, ego: Tensor, collaborators: list[Tensor]) -> Tensor:
        """``[B, 1 + len(collaborators), Y, X]`` per-pixel weights; index 0 is the ego."""
        ego_term = self.ego_conv(ego)
        logits = torch.cat(
            [self.score(ego_term + self.candidate_conv(f)) for f in [ego, *collaborators]], dim=1
        )
        return logits.softmax(dim=1)

    def forward(self, ego: Tensor, collaborators: list[Tensor]) -> Tensor:
        if not collaborators:
            return ego
        weights = self.weights(ego, collaborators)
        stacked = torch.stack([ego, *collaborators], dim=1)  # [B, N, C, Y, X]
        return (weights[:, :, None] * stacked).sum(dim=1)
