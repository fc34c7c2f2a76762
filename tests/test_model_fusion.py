"""Pixel-weighted fusion: weights positive, summing to 1 over the ego and its peers, well-defined."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

from rsdfm.models.fusion import PixelWeightedFusion


def paper_fusion(fusion: PixelWeightedFusion, bev_ego: Tensor, candidates: list[Tensor]) -> Tensor:
    """Eqs. 10–11 written out in float64 with the module's parameters: φ_j = exp(φ_conv([F_bev; F_j])),
    φ_conv = one 3×3 convolution over the concatenation, BatchNorm (running statistics), ReLU and a 1×1
    convolution; W_j = φ_j / Σ_k φ_k; F_fused = Σ_j W_j F_j."""
    norm, _, last = fusion.score
    over_concatenation = torch.cat([fusion.ego_conv.weight, fusion.candidate_conv.weight], dim=1).double()

    def per_channel(values: Tensor) -> Tensor:
        return values.detach().double()[None, :, None, None]

    phis = []
    for candidate in candidates:
        hidden = F.conv2d(torch.cat([bev_ego, candidate], dim=1).double(), over_concatenation, padding=1)
        hidden = (hidden - per_channel(norm.running_mean)) / (per_channel(norm.running_var) + norm.eps).sqrt()
        hidden = (hidden * per_channel(norm.weight) + per_channel(norm.bias)).clamp(min=0)
        phis.append(F.conv2d(hidden, last.weight.double(), last.bias.double()).exp())
    total = sum(phis)
    return sum(phi / total * candidate.double() for phi, candidate in zip(phis, candidates, strict=True))


def test_fusion_is_the_papers_normalised_weighted_sum() -> None:
    torch.manual_seed(0)
    fusion = PixelWeightedFusion(8).eval()
    norm = fusion.score[0]
    with torch.no_grad():  # statistics and an affine map of a trained network, not the identity at init
        norm.running_mean.uniform_(-0.5, 0.5)
        norm.running_var.uniform_(0.5, 2.0)
        norm.weight.uniform_(0.5, 1.5)
        norm.bias.uniform_(-0.5, 0.5)
    ego = torch.randn(2, 8, 6, 7)
    candidates = [ego, *(torch.randn(2, 8, 6, 7) for _ in range(3))]
    with torch.no_grad():
        fused = fusion(ego, candidates)
    torch.testing.assert_close(fused.double(), paper_fusion(fusion, ego, candidates), atol=1e-5, rtol=1e-5)


def test_weights_are_positive_and_sum_to_one_per_pixel() -> None:
    torch.manual_seed(0)
    fusion = PixelWeightedFusion(8).eval()
    ego = torch.randn(2, 8, 6, 7)
    peers = [torch.randn(2, 8, 6, 7) for _ in range(3)]
    weights = fusion.weights(ego, [ego, *peers])
    assert weights.shape == (2, 4, 6, 7)
    assert (weights > 0).all()
    torch.testing.assert_close(weights.sum(dim=1), torch.ones(2, 6, 7))


def test_normalisation_stays_finite_for_extreme_scores() -> None:
    fusion = PixelWeightedFusion(4).eval()
    ego = torch.full((1, 4, 3, 3), 1e4)
    peers = [torch.full((1, 4, 3, 3), -1e4), torch.zeros(1, 4, 3, 3)]
    weights = fusion.weights(ego, [ego, *peers])
    assert weights.isfinite().all()
    torch.testing.assert_close(weights.sum(dim=1), torch.ones(1, 3, 3))


def test_without_peers_the_fusion_returns_the_egos_own_candidate() -> None:
    fusion = PixelWeightedFusion(4)
    ego, own = torch.randn(1, 4, 5, 5), torch.randn(1, 4, 5, 5)
    assert fusion(ego, [ego]) is ego
    assert fusion(ego, [own]) is own
