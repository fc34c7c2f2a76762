"""Training loop: AdamW, warmup + cosine schedule, periodic validation, checkpoints, CSV log, DDP on gloo.

Runs as one process, or unchanged under ``torchrun --nproc_per_node K`` (each rank takes a shard of every
epoch; gradients are averaged by DistributedDataParallel on the gloo backend; rank 0 logs, validates and
writes checkpoints). Deterministic for a seed: the model is initialised from the seed, the epoch order
comes from a sampler seeded with it, and the run is single-threaded data loading by default.

A run directory holds ``config.yaml`` (the resolved config), ``log.csv``, and ``checkpoints/last.pt`` and
``best.pt`` (highest long-range RS-DFM val mAP). Each checkpoint holds the full config, so it alone rebuilds
the model. ``--resume`` continues from ``last.pt`` at the start of the epoch after the last completed one.
"""

from __future__ import annotations

import csv
import math
import os
import random
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
from torch import nn

from rsdfm.config import RunConfig, config_from_dict
from rsdfm.errors import InputError, UsageError
from rsdfm.models import RSDFM, build_model
from rsdfm.models.heads.detection import build_targets, detection_loss
from rsdfm.train.evaluation import ego_ground_truth, evaluate, format_table, frame_inputs

LOG_FIELDS = (
    "time",
    "epoch",
    "step",
    "lr",
    "loss",
    "heatmap",
    "regression",
    "val_rsdfm_mAP",
    "val_no_collab_mAP",
)


@dataclass(frozen=True)
class Distributed:
    rank: int
    world_size: int

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @classmethod
    def from_environment(cls) -> Distributed:
        """Join the torchrun process group (gloo) if launched by torchrun, else a single process."""
        world_size = int(os.environ.get("WORLD_SIZE", "1"))
        if world_size > 1 and not dist.is_initialized():
            dist.init_process_group(backend="gloo")
        return cls(rank=int(os.environ.get("RANK", "0")), world_size=world_size)

    def agree(self, flag: bool) -> bool:
        """True on every rank if it is true on any (e.g. a time budget reached on rank 0)."""
        if self.world_size == 1:
            return flag
        value = torch.tensor([1.0 if flag else 0.0])
        dist.all_reduce(value, op=dist.ReduceOp.MAX)
        return bool(value.item())

    def barrier(self) -> None:
        if self.world_size > 1:
            dist.barrier()


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


# DataConfig fields that follow from the model config (one source of truth for image size and grids).
MODEL_OWNED_DATA_KEYS = ("image_size", "half_extent", "resolution", "short_half_extent")


def data_config(config: RunConfig) -> Any:
    """The loader's DataConfig: image size and grids from the model, everything else from ``data``."""
    from rsdfm.data import DataConfig

    clash = sorted(set(config.data) & set(MODEL_OWNED_DATA_KEYS))
    if clash:
        raise UsageError(f"config data.{clash[0]} is set by the model section; remove it from data")
    encoder, bev = config.model.encoder, config.model.bev
    try:
        return DataConfig(
            image_size=(encoder.image_width, encoder.image_height),
            half_extent=bev.half_extent,
            resolution=bev.resolution,
            short_half_extent=bev.short_half_extent,
            **config.data,
        )
    except TypeError as exc:
        raise UsageError(f"config section data: {exc}") from None


def make_dataset(config: RunConfig, root: Path, split: str) -> Any:
    """The dataset split a run trains or evaluates on."""
    from rsdfm.data import AirCoDataset

    if not Path(root).is_dir():
        raise InputError(f"dataset directory {root} does not exist")
    return AirCoDataset(root, split, data_config(config))


def make_loader(dataset: Any, config: RunConfig, shuffle: bool, distributed: Distributed) -> Any:
    from torch.utils.data import DataLoader, DistributedSampler, RandomSampler, SequentialSampler

    from rsdfm.data import collate

    if distributed.world_size > 1:
        sampler = DistributedSampler(
            dataset,
            num_replicas=distributed.world_size,
            rank=distributed.rank,
            shuffle=shuffle,
            seed=config.seed,
        )
    elif shuffle:
        sampler = RandomSampler(dataset, generator=torch.Generator().manual_seed(config.seed))
    else:
        sampler = SequentialSampler(dataset)
    return DataLoader(
        dataset,
        batch_size=config.train.batch_size,
        sampler=sampler,
        num_workers=config.train.num_workers,
        collate_fn=collate,
        drop_last=shuffle,
    )


def lr_factor(step: int, warmup: int, total: int) -> float:
    """Linear warmup to 1, then cosine decay to 1 % over the remaining steps."""
    if step < warmup:
        return (step + 1) / warmup
    progress = min(1.0, (step - warmup) / max(1, total - warmup))
    return 0.01 + 0.99 * 0.5 * (1 + math.cos(math.pi * progress))


def save_checkpoint(path: Path, model: RSDFM, config: RunConfig, **state: Any) -> None:
    """Write atomically (a killed run never leaves a half-written checkpoint behind)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    torch.save({"config": config.to_dict(), "model": model.state_dict(), **state}, tmp)
    tmp.replace(path)


def load_checkpoint(path: Path) -> tuple[dict[str, Any], RunConfig]:
    """A checkpoint dict and the config it holds (clear errors for a missing or foreign file)."""
    if not Path(path).is_file():
        raise InputError(f"checkpoint {path} does not exist")
    try:
        checkpoint = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as exc:  # torch raises several types for a file that is not a checkpoint
        raise InputError(f"checkpoint {path} cannot be read: {exc}") from None
    if not isinstance(checkpoint, dict) or "config" not in checkpoint or "model" not in checkpoint:
        raise InputError(f"{path} is not an rsdfm checkpoint (no config/model)")
    return checkpoint, config_from_dict(checkpoint["config"])


def model_from_checkpoint(path: Path) -> tuple[RSDFM, RunConfig, dict[str, Any]]:
    """Rebuild the model of a checkpoint and load its weights (stored in any float dtype)."""
    checkpoint, config = load_checkpoint(path)
    model = build_model(config)
    state = {k: v.float() if v.is_floating_point() else v for k, v in checkpoint["model"].items()}
    model.load_state_dict(state)
    return model, config, checkpoint


def training_loss(
    model: nn.Module, core: RSDFM, batch: dict[str, Any], config: RunConfig
) -> dict[str, torch.Tensor]:
    """Detection loss of every ego of a batch, fusing its peers' messages through the crate."""
    outputs = model(*frame_inputs(batch), modes=("rsdfm",), quant=config.train.wire_quant)
    boxes, labels = ego_ground_truth(batch, core.grid)
    targets = build_targets(boxes, labels, core.grid, len(config.model.classes), config.model.head)
    return detection_loss(outputs.heads["rsdfm"], targets, config.model.head)


def train(config: RunConfig, data_dir: Path, out_dir: Path, resume: bool = False) -> Path:
    """Train ``config`` on ``data_dir`` into ``out_dir``; returns the path of the last checkpoint."""
    import yaml
    from tqdm import tqdm

    distributed = Distributed.from_environment()
    out_dir = Path(out_dir)
    last_path, best_path = out_dir / "checkpoints" / "last.pt", out_dir / "checkpoints" / "best.pt"
    checkpoint = None
    if resume:
        checkpoint, config = load_checkpoint(last_path)
    elif last_path.exists():
        raise UsageError(
            f"{out_dir} already holds a run; pass --resume to continue it or choose another --out"
        )
    seed_everything(config.seed)
    train_set = make_dataset(config, data_dir, "train")
    val_set = make_dataset(config, data_dir, "val")
    if len(train_set) == 0:
        raise InputError(f"{data_dir} has no training samples")
    train_loader = make_loader(train_set, config, shuffle=True, distributed=distributed)
    val_loader = make_loader(val_set, config, shuffle=False, distributed=Distributed(0, 1))

    core = build_model(config)
    optimizer = torch.optim.AdamW(
        core.parameters(), lr=config.train.lr, weight_decay=config.train.weight_decay
    )
    total_steps = config.train.epochs * len(train_loader)
    scheduler = torch.optim.lr_scheduler.LambdaLR(
        optimizer, lambda step: lr_factor(step, config.train.warmup_steps, total_steps)
    )
    start_epoch, step, train_seconds, best_map = 0, 0, 0.0, -1.0
    if checkpoint is not None:
        core.load_state_dict(checkpoint["model"])
        optimizer.load_state_dict(checkpoint["optimizer"])
        scheduler.load_state_dict(checkpoint["scheduler"])
        start_epoch, step = checkpoint["epochs_done"], checkpoint["step"]
        train_seconds, best_map = checkpoint["train_seconds"], checkpoint["best_val_map"]
    model: nn.Module = core
    if distributed.world_size > 1:
        model = nn.parallel.DistributedDataParallel(core)

    log_path = out_dir / "log.csv"
    if distributed.is_main:
        out_dir.mkdir(parents=True, exist_ok=True)
        (out_dir / "config.yaml").write_text(yaml.safe_dump(config.to_dict(), sort_keys=False))
        if not log_path.exists():
            with log_path.open("w", newline="") as f:
                csv.writer(f).writerow(LOG_FIELDS)
    budget = config.train.time_budget_minutes * 60

    def log_row(epoch: int, values: dict[str, Any]) -> None:
        if distributed.is_main:
            with log_path.open("a", newline="") as f:
                row = {"time": round(train_seconds, 1), "epoch": epoch, "step": step, **values}
                csv.writer(f).writerow([row.get(k, "") for k in LOG_FIELDS])

    def checkpoint_state(epochs_done: int) -> dict[str, Any]:
        return {
            "optimizer": optimizer.state_dict(),
            "scheduler": scheduler.state_dict(),
            "epochs_done": epochs_done,
            "step": step,
            "train_seconds": train_seconds,
            "best_val_map": best_map,
        }

    out_of_time = False
    for epoch in range(start_epoch, config.train.epochs):
        if hasattr(train_loader.sampler, "set_epoch"):
            train_loader.sampler.set_epoch(epoch)
        model.train()
        bar = tqdm(
            train_loader, desc=f"epoch {epoch + 1}/{config.train.epochs}", disable=not distributed.is_main
        )
        for batch in bar:
            started = time.perf_counter()
            losses = training_loss(model, core, batch, config)
            optimizer.zero_grad(set_to_none=True)
            losses["total"].backward()
            nn.utils.clip_grad_norm_(core.parameters(), config.train.grad_clip)
            optimizer.step()
            scheduler.step()
            step += 1
            train_seconds += time.perf_counter() - started
            bar.set_postfix(loss=f"{losses['total'].item():.3f}")
            if step % config.train.log_every_steps == 0:
                log_row(
                    epoch + 1,
                    {
                        "lr": f"{scheduler.get_last_lr()[0]:.3g}",
                        **{k: f"{losses[k].item():.4f}" for k in ("heatmap", "regression")},
                        "loss": f"{losses['total'].item():.4f}",
                    },
                )
            out_of_time = distributed.agree(budget > 0 and train_seconds >= budget)
            if out_of_time:
                break
        epochs_done = epoch + 1 if not out_of_time else epoch
        last_epoch = out_of_time or epoch + 1 == config.train.epochs
        if distributed.is_main and (last_epoch or (epoch + 1) % config.train.val_every_epochs == 0):
            result = evaluate(core, val_loader, config) if len(val_set) else None
            if result is not None:
                print(format_table(result))
                rsdfm_map = result["methods"]["rsdfm"]["long"]["mAP"] or 0.0
                log_row(
                    epoch + 1,
                    {
                        "val_rsdfm_mAP": f"{rsdfm_map:.4f}",
                        "val_no_collab_mAP": f"{result['methods']['no_collab']['long']['mAP'] or 0.0:.4f}",
                    },
                )
                if rsdfm_map > best_map:
                    best_map = rsdfm_map
                    save_checkpoint(best_path, core, config, **checkpoint_state(epochs_done), val=result)
        if distributed.is_main:
            save_checkpoint(last_path, core, config, **checkpoint_state(epochs_done))
        distributed.barrier()
        if out_of_time:
            if distributed.is_main:
                print(f"time budget of {config.train.time_budget_minutes:g} min reached after {step} steps")
            break
    if distributed.world_size > 1:
        dist.destroy_process_group()
    return last_path
