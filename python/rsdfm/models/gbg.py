"""Generalized BEV Generation (paper §GBG): ground-bounded relative depth, frustum lifting, BEV pooling.

For each feature pixel (u, v) the ray meets the ground plane at depth D(u, v) (paper eq. 3,
:func:`rsdfm.geometry.depth_upper_bound`). The depth head predicts a categorical distribution over bins
whose depths depend on ``depth_bins``:

- ``relative`` (the paper): fractions t_k = (k + ½)/K of D(u, v), so every bin lies between the camera
  and the ground whatever the altitude and pitch;
- ``height`` (the DHD variant): heights h_k uniform in [z_min, z_max]; the point at height h on the ray
  lies at depth D·(1 − h/H) for a camera at height H;
- ``absolute`` (plain LSS): depths uniform in [min_depth, max_depth], the same for every pixel.

The frustum (context features ⊗ depth probabilities) is projected with K and the camera pose into the
UAV's ground frame and sum-pooled over z ∈ [z_min, z_max) into ``[B, C, Y, X]``. The scatter indices
depend only on the camera geometry, so they are computed once and reused while it is unchanged.
"""

from __future__ import annotations

import hashlib
from collections import OrderedDict
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from rsdfm.config import GbgConfig
from rsdfm.data.config import GridConfig
from rsdfm.geometry import BevGrid, depth_upper_bound, world_to_ground_points


def feature_pixel_centres(feature_shape: tuple[int, int], stride: int) -> Tensor:
    """``[Hf·Wf, 2]`` image coordinates (u, v) of the feature cells' centres, row-major.

    Feature cell (i, j) pools the image pixels that cover [j·s, (j+1)·s) × [i·s, (i+1)·s) in the
    pixel-corner convention of :mod:`rsdfm.geometry` (the one K is given in), so its centre is
    ((j + ½)·s, (i + ½)·s).
    """
    rows, cols = feature_shape
    v = (torch.arange(rows, dtype=torch.float64) + 0.5) * stride
    u = (torch.arange(cols, dtype=torch.float64) + 0.5) * stride
    vv, uu = torch.meshgrid(v, u, indexing="ij")
    return torch.stack([uu.reshape(-1), vv.reshape(-1)], dim=-1)


def bin_depths(
    config: GbgConfig,
    bev: GridConfig,
    depth_bound: Tensor,
    camera_height: Tensor,
    fractions: Tensor | None = None,
) -> Tensor:
    """Camera depth of every bin at every pixel.

    Args:
        depth_bound: ``[B, P]`` D(u, v) in metres.
        camera_height: ``[B]`` camera height above the ground.
        fractions: ``[K]`` positions of the bins in their unit interval; default the bin centres (k + ½)/K.

    Returns:
        ``[B, K, P]`` depths in metres along the optical axis.
    """
    if fractions is None:
        fractions = (torch.arange(config.num_bins, dtype=depth_bound.dtype) + 0.5) / config.num_bins
    t = fractions.to(depth_bound).view(1, -1, 1)
    if config.depth_bins == "relative":
        return t * depth_bound[:, None, :]
    if config.depth_bins == "height":
        heights = bev.z_min + t * (bev.z_max - bev.z_min)
        ratio = (1.0 - heights / camera_height.view(-1, 1, 1)).clamp(min=1e-3)
        return ratio * depth_bound[:, None, :]
    depth = config.min_depth + t * (config.max_depth - config.min_depth)
    return depth.expand(depth_bound.shape[0], -1, depth_bound.shape[1])


def frustum_points(
    config: GbgConfig,
    bev: GridConfig,
    intrinsics: Tensor,
    cam_to_world: Tensor,
    ground_pose: Tensor,
    feature_shape: tuple[int, int],
    stride: int,
    fractions: Tensor | None = None,
) -> Tensor:
    """Frustum points of every (bin, feature pixel) in each view's UAV ground frame.

    Args:
        intrinsics: ``[B, 3, 3]`` K of the stored image; ``cam_to_world``: ``[B, 4, 4]``;
        ground_pose: ``[B, 3]`` (x, y, yaw) of the ground frame each view's BEV is expressed in.

    Returns:
        ``[B, K, Hf, Wf, 3]`` (x, y, z) in metres, z = height above ground, float64.
    """
    intrinsics, cam_to_world, ground_pose = (
        t.detach().double().cpu() for t in (intrinsics, cam_to_world, ground_pose)
    )
    batch = intrinsics.shape[0]
    pixels = feature_pixel_centres(feature_shape, stride)  # [P, 2]
    bound = depth_upper_bound(
        pixels.expand(batch, -1, -1), intrinsics, cam_to_world, config.max_depth
    )  # [B, P]
    depths = bin_depths(config, bev, bound, cam_to_world[:, 2, 3], fractions)  # [B, K, P]
    homogeneous = torch.cat([pixels, torch.ones(pixels.shape[0], 1, dtype=pixels.dtype)], dim=-1)  # [P, 3]
    rays = torch.linalg.solve(intrinsics, homogeneous.T.expand(batch, -1, -1))  # [B, 3, P], unit optical z
    cam_points = rays[:, None] * depths[:, :, None, :]  # [B, K, 3, P]
    world = (
        torch.einsum("bij,bkjp->bkpi", cam_to_world[:, :3, :3], cam_points)
        + cam_to_world[:, None, None, :3, 3]
    )
    points = world.clone()
    for b in range(batch):
        points[b, ..., :2] = world_to_ground_points(world[b, ..., :2], ground_pose[b])
    return points.view(batch, depths.shape[1], *feature_shape, 3)


@dataclass(frozen=True)
class PoolingIndex:
    """Where each kept frustum point goes (points outside the grid or the z range are dropped).

    ``point`` indexes the flattened depth probabilities ``[B·K·Hf·Wf]``, ``pixel`` the flattened
    feature rows ``[B·Hf·Wf]`` and ``cell`` the flattened BEV ``[B·Y·X]``; all ``[P]``, sorted by cell.
    """

    point: Tensor
    pixel: Tensor
    cell: Tensor


def pooling_index(points: Tensor, grid: BevGrid, z_range: tuple[float, float]) -> PoolingIndex:
    """Scatter indices of ``points [B, K, Hf, Wf, 3]`` (ground frame) into ``grid``."""
    _, bins, rows, cols, _ = points.shape
    height, width = grid.shape
    col = torch.floor((points[..., 0] - grid.x_min) / grid.resolution).long()
    row = torch.floor((points[..., 1] - grid.y_min) / grid.resolution).long()
    z = points[..., 2]
    kept = (col >= 0) & (col < width) & (row >= 0) & (row < height) & (z >= z_range[0]) & (z < z_range[1])
    b, k, i, j = kept.nonzero(as_tuple=True)
    cell = (b * height + row[kept]) * width + col[kept]
    order = torch.argsort(cell, stable=True)
    point = ((b * bins + k) * rows + i) * cols + j
    pixel = (b * rows + i) * cols + j
    return PoolingIndex(point=point[order], pixel=pixel[order], cell=cell[order])


def bev_pool(features: Tensor, depth_probs: Tensor, index: PoolingIndex, grid: BevGrid) -> Tensor:
    """Sum-pool the frustum ``features ⊗ depth_probs`` into the BEV.

    Args:
        features: ``[B, C, Hf, Wf]`` context features; ``depth_probs``: ``[B, K, Hf, Wf]``.

    Returns:
        ``[B, C, Y, X]`` in each view's UAV ground frame, in float32 or wider (a pillar sums many frustum
        points: not in bfloat16, as autocast would have it).
    """
    batch, channels = features.shape[:2]
    height, width = grid.shape
    dtype = torch.promote_types(features.dtype, torch.float32)
    rows = features.to(dtype).permute(0, 2, 3, 1).reshape(-1, channels)
    weights = depth_probs.to(dtype).reshape(-1)[index.point]
    values = rows[index.pixel] * weights[:, None]
    bev = rows.new_zeros(batch * height * width, channels).index_add_(0, index.cell, values)
    return bev.view(batch, height, width, channels).permute(0, 3, 1, 2).contiguous()


class _ResidualBlock(nn.Module):
    """Two 3×3 convolutions with an identity shortcut."""

    def __init__(self, channels: int) -> None:
        super().__init__()
        self.body = nn.Sequential(
            nn.Conv2d(channels, channels, 3, padding=1, bias=False),
            nn.BatchNorm2d(channels),
            nn.ReLU(inplace=True),
            nn.Conv2d(channels, channels, 3, padding=1, bias=False),
            nn.BatchNorm2d(channels),
        )

    def forward(self, x: Tensor) -> Tensor:
        return torch.relu(x + self.body(x))


class GeneralizedBevGeneration(nn.Module):
    """Image features ``[B, C_in, Hf, Wf]`` → ``F_bev [B, C, Y, X]`` in its ground frame."""

    def __init__(
        self,
        in_channels: int,
        channels: int,
        config: GbgConfig,
        bev: GridConfig,
        stride: int,
        cache_size: int = 32,
    ) -> None:
        super().__init__()
        self.config = config
        self.bev = bev
        self.stride = stride
        self.channels = channels
        self.grid = BevGrid.square(bev.half_extent, bev.resolution)
        # Φ_depth and the context features share one trunk (as in LSS): K depth logits + C channels.
        self.depth_net = nn.Sequential(
            nn.Conv2d(in_channels, in_channels, 3, padding=1, bias=False),
            nn.BatchNorm2d(in_channels),
            nn.ReLU(inplace=True),
            nn.Conv2d(in_channels, config.num_bins + channels, 1),
        )
        # The "reduction" after sum pooling: a small BEV encoder that turns pooled pillars into features.
        self.bev_encoder = _ResidualBlock(channels)
        self._cache: OrderedDict[str, PoolingIndex] = OrderedDict()
        self._cache_size = cache_size

    def pooling_index_for(
        self, intrinsics: Tensor, cam_to_world: Tensor, ground_pose: Tensor, feature_shape: tuple[int, int]
    ) -> PoolingIndex:
        """Cached :class:`PoolingIndex` for this camera geometry (keyed by its exact values)."""
        digest = hashlib.blake2b(digest_size=16)
        for tensor in (intrinsics, cam_to_world, ground_pose):
            digest.update(tensor.detach().float().cpu().contiguous().numpy().tobytes())
        digest.update(repr(feature_shape).encode())
        key = digest.hexdigest()
        index = self._cache.get(key)
        if index is None:
            points = frustum_points(
                self.config, self.bev, intrinsics, cam_to_world, ground_pose, feature_shape, self.stride
            )
            index = pooling_index(points, self.grid, (self.bev.z_min, self.bev.z_max))
            self._cache[key] = index
            if len(self._cache) > self._cache_size:
                self._cache.popitem(last=False)
        else:
            self._cache.move_to_end(key)
        return index

    def forward(
        self, features: Tensor, intrinsics: Tensor, cam_to_world: Tensor, ground_pose: Tensor
    ) -> Tensor:
        return self.bev_encoder(self.pool(features, intrinsics, cam_to_world, ground_pose))

    def pool(self, features: Tensor, intrinsics: Tensor, cam_to_world: Tensor, ground_pose: Tensor) -> Tensor:
        """The frustum of each view sum-pooled into pillars ``[B, C, Y, X]`` of the ground frame at
        ``ground_pose [B, 3]`` (before the BEV encoder): any camera's view into any frame on the same
        ground, as a multi-view lift sums several views into one frame."""
        out = self.depth_net(features)
        depth_probs = out[:, : self.config.num_bins].softmax(dim=1)
        context = out[:, self.config.num_bins :]
        rows, cols = features.shape[-2:]
        index = self.pooling_index_for(intrinsics, cam_to_world, ground_pose, (rows, cols))
        if index.cell.device != features.device:
            index = PoolingIndex(*(t.to(features.device) for t in (index.point, index.pixel, index.cell)))
        return bev_pool(context, depth_probs, index, self.grid)
