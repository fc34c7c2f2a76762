"""Pixel-weighted fusion: weights positive, summing to 1 over the ego and its peers, well-defined."""

from __future__ import annotations

import torch

from rsdfm.models.fusion import PixelWeightedFusion


def test_weights_are_positive_and_sum_to_one_per_pixel() -> None:
    torch.manual_seed(0)
    fusion = PixelWeightedFusion(8).eval()
    ego = torch.randn(2, 8, 6, 7)
    peers = [torch.randn(2, 8, 6, 7) for _ in range(3)]
    weights = fusion.weights(ego, [ego, *peers])
    assert weights.shape == (2, 4, 6, 7)
    assert (weights > 0).all()
    torch.testing.assert_close(weights.sum(dim=1), torch.ones(2, 6, 7))
    fused = fusion(ego, [ego, *peers])
    expected = sum(weights[:, j : j + 1] * f for j, f in enumerate([ego, *peers]))
    torch.testing.assert_close(fused, expected)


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
