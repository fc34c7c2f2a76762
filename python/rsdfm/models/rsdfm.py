"""RS-DFM: the stages composed, one UAV at a time (a live session) or a batch of frames (training, eval).

Per UAV: ``encode_view`` (Swin + neck → GBG → F_bev in its ground frame) → ``compress`` (HLFDC) →
the crate (:mod:`rsdfm.models.exchange`) → every peer warps the message into its own frame → ``fuse``
(the ego's own features with each peer's F_col) → ``heads`` → ``decode_detections``. Every UAV is an
ego in turn; ``no_collab`` is the same network with the peers' messages withheld.
"""

from __future__ import annotations

from torch import Tensor, nn

from rsdfm.config import ModelConfig, RunConfig
from rsdfm.data.config import CLASSES, GridConfig
from rsdfm.models.encoder import ImageEncoder
from rsdfm.models.exchange import CrateExchange
from rsdfm.models.fusion import PixelWeightedFusion
from rsdfm.models.gbg import GeneralizedBevGeneration
from rsdfm.models.heads.detection import CenterHead, decode_detections
from rsdfm.models.hlfdc import HlfdcEncoder, LowFrequencyUpsampler, collaborative_features

MODES = ("no_collab", "rsdfm")


class RSDFM(nn.Module):
    def __init__(self, config: ModelConfig, grid: GridConfig) -> None:
        super().__init__()
        self.config = config
        self.grid = grid.long_grid
        self.encoder = ImageEncoder(config.encoder)
        self.gbg = GeneralizedBevGeneration(
            config.encoder.neck_channels, config.channels, config.gbg, grid, self.encoder.stride
        )
        half = config.channels // 2
        self.hlfdc = HlfdcEncoder(config.channels, config.hlfdc) if config.hlfdc.enabled else None
        self.upsampler = LowFrequencyUpsampler(half, config.hlfdc.window) if config.hlfdc.enabled else None
        self.fusion = PixelWeightedFusion(config.channels)
        self.head = CenterHead(config.channels, len(CLASSES), config.head)

    @property
    def window(self) -> int:
        """The HLFDC window M written into each message (1 when the full BEV is sent)."""
        return self.config.hlfdc.window if self.hlfdc is not None else 1

    # --- the stages, one call per UAV in a session ---------------------------------------------------

    def encode_view(
        self, images: Tensor, intrinsics: Tensor, cam_to_world: Tensor, ground_pose: Tensor
    ) -> Tensor:
        """``images [B, 3, H, W]`` in [0, 1], K ``[B, 3, 3]``, pose ``[B, 4, 4]``, ground pose ``[B, 3]``
        → ``F_bev [B, C, Y, X]`` in each UAV's ground frame."""
        features = self.encoder(images)
        return self.gbg(features, intrinsics, cam_to_world, ground_pose)

    def compress(self, bev: Tensor) -> dict[str, Tensor]:
        """``F_bev [B, C, Y, X]`` → the maps to send: ``high [B, C/2, Y, X]`` and ``low [B, C/2, Y/M, X/M]``
        (or ``full [B, C, Y, X]`` with HLFDC off)."""
        return self.hlfdc(bev) if self.hlfdc is not None else {"full": bev}

    def ego_candidate(self, bev_ego: Tensor, own_message: dict[str, Tensor] | None = None) -> Tensor:
        """What the ego contributes to the fusion (``hlfdc.ego_candidate``): ``F_bev_ego`` itself, or its
        own ``F_col`` from ``own_message`` (its :meth:`compress` output, computed here if not given)."""
        if self.hlfdc is None or self.config.hlfdc.ego_candidate == "bev":
            return bev_ego
        message = own_message if own_message is not None else self.compress(bev_ego)
        return collaborative_features(message, self.upsampler)

    def fuse(
        self,
        bev_ego: Tensor,
        received: list[dict[str, Tensor]],
        own_message: dict[str, Tensor] | None = None,
    ) -> Tensor:
        """``F_bev_ego [B, C, Y, X]`` and peers' messages already warped into the ego frame → ``F_fused``."""
        collaborators = [collaborative_features(message, self.upsampler) for message in received]
        return self.fusion(bev_ego, [self.ego_candidate(bev_ego, own_message), *collaborators])

    def heads(self, fused: Tensor) -> dict[str, Tensor]:
        return self.head(fused)

    def decode_detections(self, outputs: dict[str, Tensor]) -> list[dict[str, Tensor]]:
        """Per batch item ``boxes [K, 9]`` in the ego ground frame, ``scores [K]``, ``labels [K]``
        (those above ``head.score_threshold``)."""
        return decode_detections(outputs, self.grid, self.config.head)

    # --- a batch of frames, every UAV an ego in turn ----------------------------------------------

    def forward(
        self,
        images: Tensor,
        intrinsics: Tensor,
        cam_to_world: Tensor,
        ground_pose: Tensor,
        modes: tuple[str, ...] = ("rsdfm",),
        exchange: CrateExchange | None = None,
    ) -> dict[str, dict[str, Tensor]]:
        """Run B frames of N UAVs: ``images [B, N, 3, H, W]``, ``intrinsics [B, N, 3, 3]``,
        ``cam_to_world [B, N, 4, 4]``, ``ground_pose [B, N, 3]``.

        Ego e = b·N + i fuses what ``exchange`` delivers from the N − 1 other UAVs of frame b (needed for
        ``rsdfm`` with N > 1). Returns the head outputs ``[B·N, ·, Y, X]`` of every mode in ``modes``, in
        ego order, each in that ego's ground frame.
        """
        bev = self.encode_view(
            images.flatten(0, 1),
            intrinsics.flatten(0, 1),
            cam_to_world.flatten(0, 1),
            ground_pose.flatten(0, 1),
        )
        # The ego's own decoupled maps, when it fuses its own F_col (local: never on the wire).
        fuses_own_col = self.hlfdc is not None and self.config.hlfdc.ego_candidate == "col"
        own = self.compress(bev) if fuses_own_col else None
        heads: dict[str, dict[str, Tensor]] = {}
        if "rsdfm" in modes:
            received: list[dict[str, Tensor]] = []
            if images.shape[1] > 1:
                if exchange is None:
                    raise ValueError("mode 'rsdfm' with several UAVs needs an exchange to send their maps")
                compressed = own if own is not None else self.compress(bev)
                received = exchange(compressed, ground_pose, self.grid, self.window)
            heads["rsdfm"] = self.heads(self.fuse(bev, received, own))
        if "no_collab" in modes:
            heads["no_collab"] = self.heads(self.fuse(bev, [], own))
        return heads


def build_model(config: RunConfig) -> RSDFM:
    """The RS-DFM network of a run config (weights initialised, none loaded)."""
    return RSDFM(config.model, config.grid)
