"""High-Low Frequency Decoupled Collaboration (paper §HLFDC, eqs. 4–9).

Sender: ``F_bev [B, C, Y, X]`` → ``high`` = window multi-head self-attention over non-overlapping M×M
windows, C/2 channels at full resolution; ``low`` = M×M average pooling (a low-pass filter that also
down-samples) then global multi-head self-attention, C/2 channels at 1/M resolution. Receiver: after the
SE(2) warp, transposed convolutions bring ``low`` back to full resolution and ``F_col = [Up(low); high]``.

With HLFDC disabled the sender transmits ``F_bev`` itself as ``full`` (the transmission ratio is 1).
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from rsdfm.config import HlfdcConfig


class MultiHeadSelfAttention(nn.Module):
    """Pre-norm multi-head self-attention over token sequences ``[N, L, C_in]`` → ``[N, L, C_out]``.

    Q, K, V are linear maps of the tokens (eq. 4), each head is softmax(QKᵀ/√D_h)V (eq. 5) and the heads'
    concatenation is projected by W_o to C_out (eq. 6). A linear shortcut C_in → C_out is added so the
    branch starts close to a projection of its input, which keeps early training stable.
    """

    def __init__(self, in_channels: int, out_channels: int, num_heads: int) -> None:
        super().__init__()
        self.num_heads = num_heads
        self.norm = nn.LayerNorm(in_channels)
        self.qkv = nn.Linear(in_channels, 3 * out_channels)
        self.out = nn.Linear(out_channels, out_channels)
        self.shortcut = nn.Linear(in_channels, out_channels)

    def forward(self, tokens: Tensor) -> Tensor:
        n, length, _ = tokens.shape
        q, k, v = self.qkv(self.norm(tokens)).view(n, length, 3, self.num_heads, -1).permute(2, 0, 3, 1, 4)
        attended = nn.functional.scaled_dot_product_attention(q, k, v)  # [N, heads, L, D_h]
        return self.out(attended.transpose(1, 2).reshape(n, length, -1)) + self.shortcut(tokens)


def window_partition(x: Tensor, window: int) -> Tensor:
    """``[B, C, Y, X]`` → ``[B·(Y/M)·(X/M), M², C]`` tokens of the non-overlapping M×M windows."""
    b, c, y, x_ = x.shape
    x = x.view(b, c, y // window, window, x_ // window, window)
    return x.permute(0, 2, 4, 3, 5, 1).reshape(-1, window * window, c)


def window_merge(tokens: Tensor, batch: int, height: int, width: int, window: int) -> Tensor:
    """Inverse of :func:`window_partition`: ``[B·nW, M², C]`` → ``[B, C, Y, X]``."""
    c = tokens.shape[-1]
    x = tokens.view(batch, height // window, width // window, window, window, c)
    return x.permute(0, 5, 1, 3, 2, 4).reshape(batch, c, height, width)


class HlfdcEncoder(nn.Module):
    """Sender side: ``F_bev [B, C, Y, X]`` → ``{"high": [B, C/2, Y, X], "low": [B, C/2, ⌈Y/M⌉, ⌈X/M⌉]}``.

    A grid that M does not divide is padded with zeros to whole windows past its last row and column (as
    Swin pads): ``high`` is cropped back to the grid; ``low`` keeps the partial windows, each the mean of
    the grid's own cells in it, on a coarse grid that reaches past the BEV's far edges by less than M
    cells (:func:`rsdfm.models.message.tensor_grid`).
    """

    def __init__(self, channels: int, config: HlfdcConfig) -> None:
        super().__init__()
        self.window = config.window
        self.high_attention = MultiHeadSelfAttention(channels, channels // 2, config.num_heads)
        self.low_attention = MultiHeadSelfAttention(channels, channels // 2, config.num_heads)

    def forward(self, bev: Tensor) -> dict[str, Tensor]:
        b, _, y, x = bev.shape
        m = self.window
        padded = nn.functional.pad(bev, (0, -x % m, 0, -y % m))
        rows, cols = padded.shape[-2:]
        high = window_merge(self.high_attention(window_partition(padded, m)), b, rows, cols, m)[..., :y, :x]
        # ceil_mode: a partial window averages the grid's cells in it only (the pad is no data).
        pooled = nn.functional.avg_pool2d(bev, kernel_size=m, stride=m, ceil_mode=True)
        tokens = pooled.flatten(2).transpose(1, 2)  # [B, ⌈Y/M⌉·⌈X/M⌉, C]: one global sequence per map
        low = self.low_attention(tokens).transpose(1, 2).reshape(b, -1, rows // m, cols // m)
        return {"high": high, "low": low}


class LowFrequencyUpsampler(nn.Module):
    """Receiver side ``Up``: ``[B, C/2, ⌈Y/M⌉, ⌈X/M⌉]`` → ``[B, C/2, M·⌈Y/M⌉, M·⌈X/M⌉]`` with transposed
    convolutions (:func:`collaborative_features` crops it to the grid).

    A power-of-two M uses log2(M) stride-2 stages; any other M one stride-M stage.
    """

    def __init__(self, channels: int, window: int) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        if window > 1 and window & (window - 1) == 0:
            for stage in range(int(math.log2(window))):
                layers.append(nn.ConvTranspose2d(channels, channels, kernel_size=2, stride=2))
                if stage < int(math.log2(window)) - 1:
                    layers += [nn.BatchNorm2d(channels), nn.ReLU(inplace=True)]
        elif window > 1:
            layers.append(nn.ConvTranspose2d(channels, channels, kernel_size=window, stride=window))
        self.layers = nn.Sequential(*layers)

    def forward(self, low: Tensor) -> Tensor:
        return self.layers(low)


def collaborative_features(message: dict[str, Tensor], upsampler: LowFrequencyUpsampler | None) -> Tensor:
    """``F_col [B, C, Y, X]`` from a warped message: ``[Up(low); high]`` (eq. 9) or the full BEV as sent."""
    if "full" in message:
        return message["full"]
    assert upsampler is not None, "an HLFDC message needs the model's upsampler"
    high = message["high"]
    low = upsampler(message["low"])[..., : high.shape[-2], : high.shape[-1]]
    return torch.cat([low, high], dim=1)


def transmission_ratio(message: dict[str, Tensor], bev_shape: tuple[int, ...]) -> float:
    """Floats sent per message over the floats of the full ``[C, Y, X]`` BEV (both per sample)."""
    sent = sum(t[0].numel() if t.dim() == 4 else t.numel() for t in message.values())
    return sent / math.prod(bev_shape[-3:])
