"""FIERY-style BEV instance segmentation head on the fused BEV of the present frame.

Outputs per BEV cell (all ``[B, ·, Y, X]`` in the ego's ground frame, row r ↔ y, column c ↔ x as in
docs/design.md §4): segmentation logits over background + the segmentation classes, the centerness heat map
(a sigmoid, as FIERY's decoder), and the offset (dx, dy) in cells from the cell to its instance centre.
Targets are the loader's ``semantic``, ``centerness`` and ``offset`` maps (:mod:`rsdfm.data.targets`).

Losses as FIERY's: class-weighted cross-entropy over the hardest ``top_k_ratio`` of the cells, L2 on the
centerness over every cell, L1 on the offset over the foreground cells only. FIERY balances them with
learned uncertainty weights; here they are fixed weights, chosen so that the three terms start at a
similar size (on the fixture at 1.5 m: top-k CE ≈ 0.2, centerness L2 ≈ 0.015, offset L1 ≈ 1.3 cells).

Instances are the post-processor's (FIERY's ``get_instance_segmentation_and_centers``,
:func:`rsdfm.models.postprocess.instances_from_centres`). Cells are ``(col, row)`` pairs throughout, the
order of the ``offset`` channels.
"""

from __future__ import annotations

from typing import Literal, cast

import torch
from torch import Tensor, nn

RegressionNorm = Literal["l1", "l2", "smooth_l1"]

# Background prior of the segmentation logits at initialisation (PowerBEV's bias 4.6): p(bg) ≈ 0.99.
BACKGROUND_PRIOR_LOGIT = 4.6


def conv_bn_relu(in_channels: int, out_channels: int, stride: int = 1) -> nn.Sequential:
    """3×3 convolution (no bias), batch norm, ReLU."""
    return nn.Sequential(
        nn.Conv2d(in_channels, out_channels, 3, stride=stride, padding=1, bias=False),
        nn.BatchNorm2d(out_channels),
        nn.ReLU(inplace=True),
    )


def output_bias(branch: nn.Module) -> Tensor:
    """The bias of a branch's output layer (its last module, a convolution with a bias), to initialise."""
    *_, output = branch.children()
    if not isinstance(output, nn.Conv2d) or output.bias is None:
        raise TypeError(f"the branch ends in {type(output).__name__}, not a convolution with a bias")
    return output.bias


def default_class_weights(num_classes: int) -> tuple[float, ...]:
    """FIERY's cross-entropy weights: 1 for the background, 2 for every foreground class."""
    return (1.0,) + (2.0,) * num_classes


class InstanceHead(nn.Module):
    """``F_fused [B, C, Y, X]`` → ``segmentation [B, K + 1, Y, X]`` logits, ``centerness [B, 1, Y, X]`` in
    [0, 1] and ``offset [B, 2, Y, X]`` in cells (dx, dy), all in the ego's ground frame.

    Args:
        channels: C of the fused BEV.
        num_classes: K foreground classes (FIERY / PowerBEV: vehicles only, K = 1).
        hidden: channels of the shared and branch convolutions.
        class_weights: cross-entropy weight per class, background first (K + 1 values; None: FIERY's
            1 for background, 2 for each class).
        top_k_ratio: the fraction of hardest cells per map the cross-entropy averages (1: all cells).
        segmentation_weight, centerness_weight, offset_weight: weights of the three loss terms.
    """

    def __init__(
        self,
        channels: int,
        num_classes: int = 1,
        hidden: int = 64,
        class_weights: tuple[float, ...] | None = None,
        top_k_ratio: float = 0.25,
        segmentation_weight: float = 1.0,
        centerness_weight: float = 10.0,
        offset_weight: float = 0.2,
    ) -> None:
        super().__init__()
        weights = default_class_weights(num_classes) if class_weights is None else tuple(class_weights)
        if len(weights) != num_classes + 1:
            raise ValueError(
                f"class_weights needs {num_classes + 1} values (background first), got {weights}"
            )
        if not 0 < top_k_ratio <= 1:
            raise ValueError(f"top_k_ratio must be in (0, 1], got {top_k_ratio}")
        self.num_classes = num_classes
        self.class_weights = weights
        self.top_k_ratio = top_k_ratio
        self.loss_weights = {
            "segmentation": segmentation_weight,
            "centerness": centerness_weight,
            "offset": offset_weight,
        }
        self.shared = conv_bn_relu(channels, hidden)
        outputs = {"segmentation": num_classes + 1, "centerness": 1, "offset": 2}
        self.branches = nn.ModuleDict(
            {
                name: nn.Sequential(conv_bn_relu(hidden, hidden), nn.Conv2d(hidden, size, 1))
                for name, size in outputs.items()
            }
        )
        segmentation_bias = output_bias(self.branches["segmentation"])
        nn.init.zeros_(segmentation_bias)
        nn.init.constant_(segmentation_bias[:1], BACKGROUND_PRIOR_LOGIT)

    def forward(self, fused: Tensor) -> dict[str, Tensor]:
        shared = self.shared(fused)
        return {
            "segmentation": self.branches["segmentation"](shared),
            "centerness": self.branches["centerness"](shared).sigmoid(),
            "offset": self.branches["offset"](shared),
        }

    def loss(self, outputs: dict[str, Tensor], targets: dict[str, Tensor]) -> dict[str, Tensor]:
        """Weighted loss terms and their ``total``.

        Args:
            outputs: :meth:`forward`'s maps.
            targets: ``semantic [B, Y, X]`` int (0 background, 1..K), ``centerness [B, 1, Y, X]`` and
                ``offset [B, 2, Y, X]`` (cells; ignored on background), as the loader builds them.
        """
        # The losses take sequences [B, T, ...]: this head's maps are one frame, T = 1.
        semantic = targets["semantic"].long().unsqueeze(1)
        predicted = {name: value.unsqueeze(1) for name, value in outputs.items()}
        terms = {
            "segmentation": segmentation_loss(
                predicted["segmentation"],
                semantic,
                torch.tensor(self.class_weights, device=semantic.device),
                self.top_k_ratio,
            ),
            "centerness": regression_loss(predicted["centerness"], targets["centerness"].unsqueeze(1), "l2"),
            "offset": regression_loss(
                predicted["offset"], targets["offset"].unsqueeze(1), "l1", mask=semantic > 0
            ),
        }
        weighted = {name: self.loss_weights[name] * value for name, value in terms.items()}
        return {**weighted, "total": cast(Tensor, sum(weighted.values()))}


# --- losses (shared with the prediction head) ---------------------------------------------------------


def _frame_mean(per_frame: Tensor, valid: Tensor | None) -> Tensor:
    """Mean of ``[B, T]`` per-frame losses over the valid frames (0, still in the graph, when none is)."""
    if valid is None:
        return per_frame.mean()
    weights = valid.to(per_frame.dtype)
    return (per_frame * weights).sum() / weights.sum().clamp(min=1.0)


def _discount(frames: int, discount: float, like: Tensor) -> Tensor:
    """``[1, T]`` weights ``discount^t``: later frames count less (FIERY / PowerBEV's future discount)."""
    return (discount ** torch.arange(frames, dtype=like.dtype, device=like.device))[None]


def segmentation_loss(
    logits: Tensor,
    target: Tensor,
    class_weights: Tensor,
    top_k_ratio: float,
    discount: float = 1.0,
    valid: Tensor | None = None,
) -> Tensor:
    """FIERY's segmentation loss: class-weighted cross-entropy averaged over the hardest cells.

    Args:
        logits: ``[B, T, K + 1, Y, X]``; target: ``[B, T, Y, X]`` int64 class ids (0 background).
        class_weights: ``[K + 1]``; each cell's cross-entropy is scaled by the weight of its target class.
        top_k_ratio: per frame, only the ``int(top_k_ratio · Y · X)`` largest cell losses are averaged.
        discount: frame t's loss is scaled by ``discount^t``.
        valid: ``[B, T]`` bool, frames to count (None: all).

    Returns:
        The mean over the valid frames of each frame's top-k mean.
    """
    batch, frames, classes, height, width = logits.shape
    cells = nn.functional.cross_entropy(
        logits.reshape(batch * frames, classes, height, width),
        target.reshape(batch * frames, height, width),
        weight=class_weights.to(logits.dtype),
        reduction="none",
    ).view(batch, frames, height * width)
    k = max(1, int(top_k_ratio * height * width))
    per_frame = cells.topk(k, dim=2).values.mean(dim=2) * _discount(frames, discount, cells)
    return _frame_mean(per_frame, valid)


def regression_loss(
    prediction: Tensor,
    target: Tensor,
    norm: RegressionNorm,
    mask: Tensor | None = None,
    discount: float = 1.0,
    valid: Tensor | None = None,
) -> Tensor:
    """FIERY's spatial regression loss: per-cell norm summed over channels, averaged over the masked cells.

    Args:
        prediction, target: ``[B, T, C, Y, X]``.
        norm: "l1", "l2" (squared error) or "smooth_l1" (Huber with β = 1, PowerBEV's flow loss).
        mask: ``[B, T, Y, X]`` bool, the cells that count (None: all), e.g. the foreground for offsets.
        discount: frame t's cells are scaled by ``discount^t``.
        valid: ``[B, T]`` bool, frames to count (None: all).

    Returns:
        The mean over the counted cells of the discounted per-cell loss; 0 (in the graph) when none counts.
    """
    per_element = {
        "l1": nn.functional.l1_loss,
        "l2": nn.functional.mse_loss,
        "smooth_l1": nn.functional.smooth_l1_loss,
    }[norm](prediction, target, reduction="none")
    frames = prediction.shape[1]
    cells = per_element.sum(dim=2) * _discount(frames, discount, per_element)[..., None, None]
    counted = torch.ones_like(cells, dtype=torch.bool) if mask is None else mask.bool()
    if valid is not None:
        counted = counted & valid.bool()[..., None, None]
    weights = counted.to(cells.dtype)
    return (cells * weights).sum() / weights.sum().clamp(min=1.0)
