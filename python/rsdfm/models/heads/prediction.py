"""PowerBEV-style trajectory prediction from the fused BEVs of the last ``past_frames + 1`` keyframes.

Input: the ego's fused BEV at each of the last ``past_frames + 1`` keyframes, each in the ego's ground
frame *at that keyframe*. The UAVs hover and drift, so every past map is first warped into the present
ego ground frame by the crate's SE(2) warp (:func:`warp_to_present`; a local warp, nothing is sent). The
first keyframes of a scene lack a past: the missing frames repeat the oldest available one, pose included.

Model (PowerBEV's multi-branch design, simplified): the warped frames stacked on channels feed two
small multi-scale conv nets (:class:`SpatioTemporalNet`), one predicting the segmentation logits
(background / foreground, the segmentation classes together as PowerBEV's vehicles) and one the backward
flow, for the present and each of the ``future_frames`` future keyframes. Backward flow at frame t is
(dx, dy) in cells from a cell of an instance to that instance's centre at t − 1 (the loader's ``flow``;
unknown, NaN, for an instance new at t, whose cells the flow loss ignores).

Losses as PowerBEV's: class-weighted top-k cross-entropy for the segmentation and smooth-L1 (or L1) on
the foreground flow, both discounted by ``future_discount^t``; frames after the end of a scene do not count.

Future instances are the post-processor's (PowerBEV's flow-based ID propagation,
:func:`rsdfm.models.postprocess.propagate_instances`): the present instances are carried to each future
frame t by looking up, for every cell, the id at t − 1 at the cell plus its predicted backward flow
(nearest cell), kept where the predicted segmentation at t is foreground.

All maps are ``[..., Y, X]`` in the present ego ground frame (row r ↔ y, column c ↔ x, docs/design.md §4).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import cast

import torch
from torch import Tensor, nn

from rsdfm.codec.torch_ops import PoseLike, warp_tensor
from rsdfm.geometry import BevGrid
from rsdfm.models.heads.segmentation import (
    BACKGROUND_PRIOR_LOGIT,
    RegressionNorm,
    conv_bn_relu,
    default_class_weights,
    regression_loss,
    segmentation_loss,
)

# --- the temporal input ------------------------------------------------------------------------------


def repeat_oldest(frames: Tensor, poses: Tensor, valid: Tensor) -> tuple[Tensor, Tensor]:
    """Fill the missing first frames of each sequence with its oldest available frame and pose.

    Args:
        frames: ``[B, T, ...]``; poses: ``[B, T, 3]``.
        valid: ``[B, T]`` bool; per item the missing frames (False) must all come before the available
            ones, and the last frame (the present) must be available.

    Returns:
        ``(frames, poses)`` of the same shapes, frame t of item b replaced by its first available frame
        wherever t precedes it.
    """
    valid = valid.bool()
    steps = torch.arange(valid.shape[1], device=valid.device)[None]
    missing = (~valid).sum(dim=1, keepdim=True)  # [B, 1]
    if not valid[:, -1].all() or not torch.equal(valid, steps >= missing):
        raise ValueError("valid must be False only on the first frames of a sequence, and True on the last")
    index = torch.maximum(steps, missing)  # [B, T]: frame t reads frame max(t, first available)
    items = torch.arange(valid.shape[0], device=valid.device)[:, None]
    return frames[items, index], poses[items, index]


def warp_to_present(frames: Tensor, poses: Tensor, grid: BevGrid, valid: Tensor | None = None) -> Tensor:
    """Warp a sequence of BEV maps into the ground frame of its last (present) keyframe.

    Args:
        frames: ``[B, T, C, Y, X]``, frame t in the ego's ground frame at keyframe t; t = T − 1 is the
            present.
        poses: ``[B, T, 3]`` the ego's ground pose (x, y, yaw) in the world at each keyframe.
        grid: the BEV grid of every frame.
        valid: ``[B, T]`` bool, which frames exist (None: all); missing ones repeat the oldest available
            frame (:func:`repeat_oldest`).

    Returns:
        ``[B, T, C, Y, X]`` all in the present ground frame (zeros where a past map does not reach).
        The present frame is passed through untouched; the others go through the crate's bilinear warp,
        whose gradient is its exact adjoint.
    """
    if valid is not None:
        frames, poses = repeat_oldest(frames, poses, valid)
    batch, steps = frames.shape[:2]
    if steps == 1:
        return frames
    present = poses[:, -1:].expand(-1, steps - 1, -1)
    past = warp_tensor(
        frames[:, :-1].flatten(0, 1), poses[:, :-1].reshape(-1, 3), present.reshape(-1, 3), grid.as_tuple()
    )
    return torch.cat([past.view(batch, steps - 1, *frames.shape[2:]), frames[:, -1:]], dim=1)


def temporal_input(history: Sequence[tuple[Tensor, PoseLike]], past_frames: int, grid: BevGrid) -> Tensor:
    """The prediction head's input from a ring of the ego's recent fused BEVs.

    Args:
        history: oldest first, the last entry the present keyframe: ``(F_fused [B, C, Y, X] in the ego's
            ground frame at that keyframe, its ground pose (x, y, yaw) [3] or [B, 3])``. Only the last
            ``past_frames + 1`` entries are used; when there are fewer (the first keyframes of a scene),
            the oldest one is repeated in front.
        past_frames: keyframes before the present the head sees.
        grid: the BEV grid.

    Returns:
        ``[B, past_frames + 1, C, Y, X]`` in the present ground frame (:func:`warp_to_present`).
    """
    if not history:
        raise ValueError("history needs at least the present keyframe")
    steps = past_frames + 1
    window = list(history)[-steps:]
    window = [window[0]] * (steps - len(window)) + window
    batch = window[-1][0].shape[0]
    frames = torch.stack([bev for bev, _ in window], dim=1)
    poses = torch.stack(
        [torch.as_tensor(pose, dtype=torch.float64).expand(batch, 3) for _, pose in window], dim=1
    )
    return warp_to_present(frames, poses, grid)


# --- the network ------------------------------------------------------------------------------------


class SpatioTemporalNet(nn.Module):
    """``[B, T_in, C, Y, X]`` → ``[B, T_out, out_channels, Y, X]``.

    The input frames are stacked on channels (PowerBEV's simplified spatio-temporal design) and pass a
    U-Net: a full-resolution stem, ``depth`` stride-2 stages doubling the width, and as many upsampling
    stages with skip connections; a 1×1 convolution gives every output frame its channels.
    """

    def __init__(
        self, in_channels: int, frames_in: int, frames_out: int, out_channels: int, hidden: int, depth: int
    ) -> None:
        super().__init__()
        self.frames_out, self.out_channels = frames_out, out_channels
        widths = [hidden * 2**level for level in range(depth + 1)]
        self.stem = nn.Sequential(
            conv_bn_relu(frames_in * in_channels, widths[0]), conv_bn_relu(widths[0], widths[0])
        )
        self.down = nn.ModuleList(
            nn.Sequential(
                conv_bn_relu(widths[i], widths[i + 1], stride=2), conv_bn_relu(widths[i + 1], widths[i + 1])
            )
            for i in range(depth)
        )
        self.up = nn.ModuleList(
            nn.Sequential(
                conv_bn_relu(widths[i + 1] + widths[i], widths[i]), conv_bn_relu(widths[i], widths[i])
            )
            for i in reversed(range(depth))
        )
        self.out = nn.Conv2d(widths[0], frames_out * out_channels, 1)

    def forward(self, frames: Tensor) -> Tensor:
        batch, _, _, height, width = frames.shape
        skips = [self.stem(frames.flatten(1, 2))]
        for stage in self.down:
            skips.append(stage(skips[-1]))
        features = skips.pop()
        for stage in self.up:
            skip = skips.pop()
            # Interpolate to the skip's size: odd grid sides do not halve exactly.
            features = nn.functional.interpolate(
                features, size=skip.shape[-2:], mode="bilinear", align_corners=False
            )
            features = stage(torch.cat([features, skip], dim=1))
        return self.out(features).view(batch, self.frames_out, self.out_channels, height, width)


class PredictionHead(nn.Module):
    """``[B, past_frames + 1, C, Y, X]`` (the :func:`temporal_input`, in the present ground frame) →
    ``segmentation [B, F + 1, 2, Y, X]`` logits (background, foreground) and ``flow [B, F + 1, 2, Y, X]``
    backward flow (dx, dy) in cells, for the present (index 0) and the F = ``future_frames`` future
    keyframes.

    Args:
        channels: C of the fused BEV.
        past_frames: keyframes before the present in the input (PowerBEV: 2, i.e. 1 s at 2 Hz).
        future_frames: future keyframes to predict (PowerBEV: 4, i.e. 2 s at 2 Hz).
        hidden: width of the full-resolution stage of each branch.
        depth: stride-2 stages of each branch.
        class_weights: cross-entropy weights (background, foreground); None: FIERY / PowerBEV's (1, 2).
        top_k_ratio: the fraction of hardest cells per frame the cross-entropy averages (1: all cells).
        future_discount: frame t's losses are scaled by ``future_discount^t`` (PowerBEV: 0.95).
        segmentation_weight, flow_weight: weights of the two loss terms.
        flow_norm: "smooth_l1" (PowerBEV) or "l1" (FIERY).
    """

    def __init__(
        self,
        channels: int,
        past_frames: int = 2,
        future_frames: int = 4,
        hidden: int = 32,
        depth: int = 2,
        class_weights: tuple[float, float] | None = None,
        top_k_ratio: float = 0.25,
        future_discount: float = 0.95,
        segmentation_weight: float = 1.0,
        flow_weight: float = 0.2,
        flow_norm: RegressionNorm = "smooth_l1",
    ) -> None:
        super().__init__()
        weights = default_class_weights(1) if class_weights is None else tuple(class_weights)
        if len(weights) != 2:
            raise ValueError(f"class_weights needs 2 values (background, foreground), got {weights}")
        if not 0 < top_k_ratio <= 1:
            raise ValueError(f"top_k_ratio must be in (0, 1], got {top_k_ratio}")
        if flow_norm not in ("l1", "smooth_l1"):
            raise ValueError(f"flow_norm must be 'l1' or 'smooth_l1', got {flow_norm!r}")
        self.past_frames, self.future_frames = past_frames, future_frames
        self.class_weights = weights
        self.top_k_ratio = top_k_ratio
        self.future_discount = future_discount
        self.loss_weights = {"segmentation": segmentation_weight, "flow": flow_weight}
        self.flow_norm: RegressionNorm = flow_norm
        frames_in, frames_out = past_frames + 1, future_frames + 1
        self.segmentation = SpatioTemporalNet(channels, frames_in, frames_out, 2, hidden, depth)
        self.flow = SpatioTemporalNet(channels, frames_in, frames_out, 2, hidden, depth)
        bias = self.segmentation.out.bias
        assert bias is not None  # the output convolution has one
        nn.init.zeros_(bias)
        nn.init.constant_(bias.view(frames_out, 2)[:, 0], BACKGROUND_PRIOR_LOGIT)

    def forward(self, frames: Tensor) -> dict[str, Tensor]:
        if frames.dim() != 5 or frames.shape[1] != self.past_frames + 1:
            raise ValueError(
                f"expected [B, {self.past_frames + 1}, C, Y, X] frames, got {list(frames.shape)}"
            )
        return {"segmentation": self.segmentation(frames), "flow": self.flow(frames)}

    def loss(self, outputs: dict[str, Tensor], targets: dict[str, Tensor]) -> dict[str, Tensor]:
        """Weighted loss terms and their ``total``; ``targets`` as :func:`prediction_targets` builds them.

        The flow counts on the foreground cells whose target is known: a NaN target (an instance new at
        that frame) is ignored, as FIERY ignores it.
        """
        segmentation = targets["segmentation"].long()
        valid = targets["valid"]
        flow = targets["flow"]
        known = ~flow.isnan().any(dim=2)
        terms = {
            "segmentation": segmentation_loss(
                outputs["segmentation"],
                segmentation,
                torch.tensor(self.class_weights, device=segmentation.device),
                self.top_k_ratio,
                self.future_discount,
                valid,
            ),
            "flow": regression_loss(
                outputs["flow"],
                flow.nan_to_num(0.0),
                self.flow_norm,
                (segmentation > 0) & known,
                self.future_discount,
                valid,
            ),
        }
        weighted = {name: self.loss_weights[name] * value for name, value in terms.items()}
        return {**weighted, "total": cast(Tensor, sum(weighted.values()))}


def prediction_targets(
    instance: Tensor, flow: Tensor, time_valid: Tensor, past_frames: int
) -> dict[str, Tensor]:
    """The prediction head's targets from the loader's temporal maps.

    Args:
        instance: ``[B, T, Y, X]`` int64 ids (0 background) for past .. present .. future, T = past_frames
            + 1 + future_frames, all in the present ground frame.
        flow: ``[B, T, 2, Y, X]`` backward flow in cells (NaN where unknown: an instance new at t).
        time_valid: ``[B, T]`` bool, False before the scene's first or after its last keyframe.
        past_frames: index of the present in T.

    Returns:
        ``segmentation [B, F + 1, Y, X]`` int64 (1 on instance cells), ``instance [B, F + 1, Y, X]``,
        ``flow [B, F + 1, 2, Y, X]`` and ``valid [B, F + 1]``: the present and future frames.
    """
    present_on = slice(past_frames, None)
    ids = instance[:, present_on].long()
    return {
        "segmentation": (ids > 0).long(),
        "instance": ids,
        "flow": flow[:, present_on],
        "valid": time_valid[:, present_on].bool(),
    }
