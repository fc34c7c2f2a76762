"""Image encoder: a timm Swin Transformer (built without pretrained weights) and a light neck.

The neck brings the selected Swin stages to the stride of the first of them (stage k has stride 4·2^k),
which is the stride at which the view transform lifts features into the BEV.
"""

from __future__ import annotations

import torch
from timm.models.swin_transformer import SwinTransformer
from torch import Tensor, nn

from rsdfm.config import EncoderConfig

# ImageNet statistics: the usual normalisation for a Swin, even when trained from scratch.
_MEAN = (0.485, 0.456, 0.406)
_STD = (0.229, 0.224, 0.225)


class ImageEncoder(nn.Module):
    """``images [B, 3, H, W]`` RGB in [0, 1] → ``features [B, neck_channels, H/s, W/s]``.

    ``s = 4·2^neck_stages[0]`` is :attr:`stride`.
    """

    mean: Tensor  # [1, 3, 1, 1] buffers: the normalisation of the backbone's inputs
    std: Tensor

    def __init__(self, config: EncoderConfig) -> None:
        super().__init__()
        self.config = config
        self.backbone = SwinTransformer(
            img_size=(config.image_height, config.image_width),
            embed_dim=config.embed_dim,
            depths=config.depths,
            num_heads=config.num_heads,
            window_size=config.window_size,
            drop_path_rate=config.drop_path,
            num_classes=0,
            # Feature maps need not be multiples of the window: timm pads inside each block.
            strict_img_size=False,
        )
        self.stages = tuple(config.neck_stages)
        # Drop what the neck never reads (later stages, the final norm, the classifier), so that every
        # parameter gets a gradient (DistributedDataParallel requires it) and checkpoints stay small.
        self.backbone.prune_intermediate_layers(list(self.stages), prune_norm=True, prune_head=True)
        self.stride = 4 * 2 ** self.stages[0]
        stage_channels = [config.embed_dim * 2**k for k in self.stages]
        self.laterals = nn.ModuleList(
            nn.Sequential(
                nn.Conv2d(c, config.neck_channels, 1, bias=False), nn.BatchNorm2d(config.neck_channels)
            )
            for c in stage_channels
        )
        self.smooth = nn.Sequential(
            nn.Conv2d(config.neck_channels, config.neck_channels, 3, padding=1, bias=False),
            nn.BatchNorm2d(config.neck_channels),
            nn.ReLU(inplace=True),
        )
        self.register_buffer("mean", torch.tensor(_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(_STD).view(1, 3, 1, 1), persistent=False)

    def feature_shape(self, image_height: int, image_width: int) -> tuple[int, int]:
        """``(H/s, W/s)`` of the features for an image of the given size (patch embedding floors)."""
        return image_height // self.stride, image_width // self.stride

    def forward(self, images: Tensor) -> Tensor:
        x = (images - self.mean) / self.std
        stages = self.backbone.forward_intermediates(x, indices=list(self.stages), intermediates_only=True)
        target = stages[0].shape[-2:]
        fused = self.laterals[0](stages[0])
        for lateral, feature in zip(self.laterals[1:], stages[1:], strict=True):
            fused = fused + nn.functional.interpolate(
                lateral(feature), size=target, mode="bilinear", align_corners=False
            )
        return self.smooth(fused)
