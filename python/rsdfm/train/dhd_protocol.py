"""DHD's evaluation protocol (``rsdfm eval --protocol dhd``): segmentation and prediction scored in one
shared BEV in the rig frame, as DHD scores Air-Co-Pred, so that rsdfm's numbers stand beside DHD's.

What DHD does (WangzcBruce/DHD: ``dhd/data.py``, ``dhd/trainer.py``, ``dhd/config/dhd.yml``) and what this
module does with it:

- Windows: only complete ones (DHD's ``get_indices`` keeps a sample only when its whole sequence lies in
  one scene): ``data.past_frames`` keyframes before the present and ``data.future_frames`` after it
  (:meth:`~rsdfm.data.dataset.AirCoDataset.complete_windows`).
- Frame and grid: the rig's (its ``LIDAR_TOP`` ego pose, yaw only), X and Y in [−50, 50] m at 0.5 m,
  200 × 200, rows along x and columns along y (DHD's maps index ``[x, y]``): :data:`DHD_GRID`.
- GT: the segmentation classes' tracks as the loader's instance targets have them (``data.visibility``,
  ``data.refine_tracks``: DHD's in the ``aircopred`` config), a box drawn only where it lies wholly in the
  grid, after the present only a track drawn by then
  (:meth:`~rsdfm.data.dataset.AirCoDataset.rig_targets`).
- Prediction of one rig-frame BEV from N egos: every UAV's segmentation and prediction head outputs
  (each in its own ground frame) are warped into the rig frame by the crate's warp
  (:func:`rsdfm.codec.torch_ops.warp_tensor`) and averaged over the UAVs whose grid covers each cell
  (class probabilities; centerness; offset and flow vectors rotated into the rig frame first), then
  decoded by the model's post-processor (:func:`fuse_in_rig`, then :mod:`rsdfm.models.postprocess`). In
  ``no_collab`` every UAV ran alone, in ``rsdfm`` with its peers' messages: the fused maps are their late
  fusion either way.
- Scores: the present's segmentation (IoU, PQ, SQ, RQ) and, as DHD's ``metric_iou_val`` and
  ``metric_panoptic_val`` over the present and future keyframes, prediction (IoU, VPQ).

The model's grid need not be DHD's: the fused ids are read at each DHD cell centre from the model's cell
that holds it (:func:`on_grid`).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np
import torch
from torch import Tensor

from rsdfm.codec.torch_ops import warp_tensor
from rsdfm.config import RunConfig
from rsdfm.data import Batch
from rsdfm.data.dataset import AirCoDataset
from rsdfm.errors import UsageError
from rsdfm.geometry import BevGrid
from rsdfm.metrics.prediction import PredictionMetric
from rsdfm.metrics.segmentation import SegmentationMetric
from rsdfm.models import MODES, RSDFM
from rsdfm.models.exchange import CrateExchange

#: DHD's BEV: X and Y bounds [−50, 50] m at 0.5 m (``LIFT.X_BOUND``, ``LIFT.Y_BOUND``).
DHD_GRID = BevGrid.square(50.0, 0.5)
PROTOCOLS = ("rsdfm", "dhd")


def rotate_vectors(vectors: Tensor, angles: Tensor) -> Tensor:
    """``[N, ..., 2, Y, X]`` vector maps (dx, dy) of N frames rotated by ``angles [N]`` (radians)."""
    c, s = torch.cos(angles), torch.sin(angles)
    rotation = torch.stack([torch.stack([c, -s], -1), torch.stack([s, c], -1)], -2).to(vectors)  # [N, 2, 2]
    shape = (len(angles),) + (1,) * (vectors.dim() - 2) + (2, 2)
    return (rotation.view(shape) @ vectors.movedim(-3, -1).unsqueeze(-1)).squeeze(-1).movedim(-1, -3)


def fuse_in_rig(
    outputs: dict[str, Tensor], ground_pose: Tensor, rig_pose: np.ndarray, grid: BevGrid
) -> dict[str, Tensor]:
    """The segmentation and prediction maps of N egos as one set in the rig frame.

    Args:
        outputs: a model's outputs of one frame's N egos (``seg.segmentation [N, C + 1, Y, X]``,
            ``seg.centerness [N, 1, Y, X]``, ``seg.offset [N, 2, Y, X]``, ``pred.segmentation
            [N, F + 1, 2, Y, X]``, ``pred.flow [N, F + 1, 2, Y, X]``), each in its ego's ground frame.
        ground_pose: ``[N, 3]`` the egos' ground poses (x, y, yaw) in the world.
        rig_pose: ``(x, y, yaw)`` of the rig in the world.
        grid: the model's BEV grid (the rig-frame maps are on the same grid, centred on the rig).

    Returns:
        The same keys, ``[1, …]`` in the rig frame: the coverage-weighted mean over the egos (logits as
        the log of the mean probabilities, vectors rotated into the rig frame first); a cell no ego's
        grid reaches is background.
    """
    n = ground_pose.shape[0]
    src = ground_pose.double().cpu()
    dst = torch.as_tensor(rig_pose, dtype=torch.float64).expand(n, 3)
    height, width = grid.shape

    def warped(maps: Tensor) -> Tensor:  # [N, ..., Y, X] → the same, in the rig frame
        flat = maps.float().reshape(n, -1, height, width)
        return warp_tensor(flat, src, dst, grid.as_tuple()).view(maps.shape)

    coverage = warped(torch.ones(n, 1, height, width)).sum(dim=0)  # [1, Y, X]
    covered = coverage > 1e-6

    def mean(maps: Tensor) -> Tensor:  # [N, ..., Y, X] → [1, ..., Y, X]
        return (warped(maps).sum(dim=0) / coverage.clamp_min(1e-6)).unsqueeze(0)

    def probabilities(logits: Tensor, dim: int) -> Tensor:  # class dim ``dim`` of [N, ...]: fused logits
        fused = mean(logits.softmax(dim=dim))
        background = torch.zeros_like(fused).index_fill_(dim, torch.tensor([0]), 1.0)
        return torch.where(covered, fused, background).clamp_min(1e-12).log()

    turn = src[:, 2] - float(rig_pose[2])
    return {
        "seg.segmentation": probabilities(outputs["seg.segmentation"], dim=1),
        "seg.centerness": mean(outputs["seg.centerness"]),
        "seg.offset": mean(rotate_vectors(outputs["seg.offset"], turn)),
        "pred.segmentation": probabilities(outputs["pred.segmentation"], dim=2),
        "pred.flow": mean(rotate_vectors(outputs["pred.flow"], turn)),
    }


def on_grid(maps: Tensor, source: BevGrid, target: BevGrid) -> Tensor:
    """Integer maps ``[..., Y_s, X_s]`` on ``source`` read at the cell centres of ``target`` (same frame):
    ``[..., Y_t, X_t]``, each cell the value of the source cell holding its centre, 0 outside ``source``."""
    if source == target:
        return maps
    xs, ys = (torch.from_numpy(c) for c in target.cell_centres())
    cols = torch.floor((xs - source.x_min) / source.resolution).long()
    rows = torch.floor((ys - source.y_min) / source.resolution).long()
    inside = ((rows >= 0) & (rows < source.height))[:, None] & ((cols >= 0) & (cols < source.width))[None, :]
    picked = maps[..., rows.clamp(0, source.height - 1)[:, None], cols.clamp(0, source.width - 1)[None, :]]
    return torch.where(inside, picked, torch.zeros_like(picked))


def dhd_layout(maps: Tensor) -> Tensor:
    """Maps ``[..., Y, X]`` (rows along y, as every rsdfm BEV) in DHD's layout ``[..., X, Y]``: rows along
    x, columns along y."""
    return maps.transpose(-1, -2)


def check_dhd_ready(model: RSDFM, dataset: AirCoDataset) -> list[int]:
    """The complete windows of ``dataset`` (UsageError where DHD's protocol cannot score the run: no
    segmentation or prediction head, no shared rig, no complete window)."""
    if model.instance_head is None or model.prediction_head is None:
        raise UsageError(
            "--protocol dhd scores segmentation and prediction: the model's tasks lack seg or pred"
        )
    windows = dataset.complete_windows()
    if not windows:
        cfg = dataset.config
        raise UsageError(
            f"{dataset.table_dir}: no scene of the split has {cfg.past_frames} + 1 + {cfg.future_frames} "
            "keyframes, a complete window, which --protocol dhd scores"
        )
    if dataset.rig_pose(windows[0]) is None:
        raise UsageError(
            f"{dataset.table_dir}: its cameras share no rig (a LIDAR_TOP or one ego pose per sample), the "
            "frame --protocol dhd scores in; our layout's datasets use the default protocol"
        )
    return windows


@torch.no_grad()
def evaluate_dhd(
    model: RSDFM,
    dataset: AirCoDataset,
    config: RunConfig,
    progress: bool = True,
    max_samples: int | None = None,
    exchange_of: Callable[[Batch], CrateExchange] | None = None,
) -> dict[str, Any]:
    """DHD's protocol over the complete windows of ``dataset`` (the first ``max_samples`` of them):
    ``methods.<mode>.dhd`` holds ``seg`` (IoU, PQ, SQ, RQ) and ``pred`` (IoU, VPQ), fractions in [0, 1];
    ``grid`` says the frame and layout; ``windows`` how many were scored."""
    from tqdm import tqdm

    from rsdfm.train.trainer import make_loader

    windows = check_dhd_ready(model, dataset)[:max_samples]
    classes = config.data.segmentation_classes
    seg = {mode: SegmentationMetric(classes) for mode in MODES}
    pred = {mode: PredictionMetric((" + ".join(classes),)) for mode in MODES}
    was_training = model.training
    model.eval()
    loader = make_loader(dataset, config.replace(train=config.train.replace(batch_size=1)), order=windows)
    for i, batch in zip(
        windows, tqdm(loader, total=len(windows), desc="eval dhd", disable=not progress), strict=True
    ):
        exchange = CrateExchange(batch.altitude) if exchange_of is None else exchange_of(batch)
        inputs = batch.to(next(model.parameters()).device)
        outputs = model(
            inputs.images,
            inputs.intrinsics,
            inputs.cam_to_world,
            inputs.ground_pose,
            MODES,
            exchange,
            inputs.past,
        )
        outputs = {  # the rig-frame fusion below warps with the crate, on the host
            mode: {name: maps.cpu() for name, maps in heads.items()} for mode, heads in outputs.items()
        }
        truth = dataset.rig_targets(i, DHD_GRID)
        gt_instance = dhd_layout(torch.from_numpy(truth["instance"]))[None]  # [1, F + 1, X, Y]
        gt_semantic = dhd_layout(torch.from_numpy(truth["semantic"]))[None]
        void = ~torch.from_numpy(truth["valid"])[None, :, None, None].expand_as(gt_instance)
        for mode in MODES:
            fused = fuse_in_rig(outputs[mode], batch.ground_pose[0], truth["pose"], model.grid)
            maps = {name: value.detach().cpu().numpy() for name, value in fused.items()}
            decoding = model.postprocessor
            classes_of_cells = decoding.semantic(maps)
            instances = decoding.decode_instances(maps, classes_of_cells)
            future = torch.from_numpy(decoding.future_instances(maps, instances))
            foreground = torch.from_numpy(decoding.future_foreground(maps, classes_of_cells))
            semantic = torch.from_numpy(classes_of_cells)

            def dhd(maps: Tensor) -> np.ndarray:
                return dhd_layout(on_grid(maps, model.grid, DHD_GRID)).numpy()

            seg[mode].update(dhd(future[:, 0]), gt_instance[:, 0].numpy(), dhd(semantic), gt_semantic.numpy())
            pred[mode].update(
                dhd(future),
                gt_instance.numpy(),
                dhd(foreground.long()),
                (gt_instance > 0).long().numpy(),
                void.numpy(),
            )
    model.train(was_training)
    x_min, x_max, y_min, y_max, resolution = DHD_GRID.as_tuple()
    return {
        "protocol": "dhd",
        "grid": {
            "frame": "rig",
            "rows": "x",
            "columns": "y",
            "x": [x_min, x_max],
            "y": [y_min, y_max],
            "resolution": resolution,
            "shape": [DHD_GRID.width, DHD_GRID.height],
        },
        "windows": len(windows),
        "methods": {
            mode: {"dhd": {"seg": seg[mode].compute(), "pred": pred[mode].compute()}} for mode in MODES
        },
    }


def format_dhd_table(result: dict[str, Any]) -> str:
    """A human table of :func:`evaluate_dhd`'s result: one row per method."""
    seg_keys, pred_keys = ("IoU", "PQ", "SQ", "RQ"), ("IoU", "VPQ")
    head = " ".join(f"{k:>7}" for k in seg_keys) + "   " + " ".join(f"{k:>7}" for k in pred_keys)
    grid = result["grid"]
    lines = [
        f"DHD protocol: {result['windows']} complete windows, one BEV in the rig frame, "
        f"X/Y [{grid['x'][0]:g}, {grid['x'][1]:g}] m at {grid['resolution']:g} m",
        f"{'':<10} {'segmentation':^31}   {'prediction':^15}",
        f"{'method':<10} {head}",
    ]
    for mode, scopes in result["methods"].items():
        scores = scopes["dhd"]
        cells = " ".join(_cell(scores["seg"][k]) for k in seg_keys) + "   "
        lines.append(f"{mode:<10} {cells}{' '.join(_cell(scores['pred'][k]) for k in pred_keys)}")
    return "\n".join(lines)


def _cell(value: float | None) -> str:
    return (
        f"{'n/a':>7}"
        if value is None or (isinstance(value, float) and math.isnan(value))
        else f"{value:7.4f}"
    )
