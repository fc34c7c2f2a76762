"""Cells of a suite: one training run each, evaluated once per wire setting, kept under a hash.

A cell's directory ``OUT/cells/<key>`` is an ``rsdfm train`` run directory (``config.yaml``,
``log.csv``, ``checkpoints/``) plus its identity ``cell.json`` and, per evaluation protocol (the split
and the bound on its samples), a folder ``val-<bound>/`` (``val-all/`` without one) of evaluations
``eval-<wire>.json`` of the last checkpoint. The key hashes everything that decides the trained model (the
resolved run config with its seed, and the dataset: its folder's name and a digest of its tables), so an
interrupted suite resumes its cells (``rsdfm train --resume``), a finished cell is read back instead of
run again, a changed cell or another dataset written at the same path gets a directory of its own, and a
new evaluation bound evaluates the cell again without training it. The thread count says how fast a cell
runs, not what it computes: it is not part of the key, so a cell resumes or is read back under any
(``--threads``). An rsdfm whose run configs resolve differently (a key added, the schema changed) gives
the same cell another key: it is trained again.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from rsdfm.benchmark.dataset_digest import dataset_digest
from rsdfm.benchmark.suite import Suite, WireChoice, overrides
from rsdfm.config import RunConfig, load_config
from rsdfm.files import exclusive, write_json

SPLIT = "val"


@dataclass(frozen=True)
class Cell:
    """One training run of a suite: the run config (seed included) that makes it."""

    config: RunConfig

    def identity(self, data: Path) -> dict[str, Any]:
        """What decides the trained model: the resolved run config and the dataset (kept in the cell as
        ``cell.json``)."""
        return {"config": decisive(self.config.to_dict()), "data": data_identity(data)}

    def key(self, data: Path) -> str:
        """12 hex digits of SHA-256 over :meth:`identity`."""
        return identity_key(self.identity(data))


def data_identity(data: Path) -> dict[str, Any]:
    """The dataset of a cell: its folder's name and :func:`~rsdfm.benchmark.dataset_digest.dataset_digest`."""
    return {"name": data.resolve().name, "tables_sha256": dataset_digest(data)}


def evaluations_dir(directory: Path, eval_max_batches: int | None) -> Path:
    """The folder of a cell's evaluations on :data:`SPLIT` bounded to ``eval_max_batches`` samples."""
    return directory / f"{SPLIT}-{'all' if eval_max_batches is None else eval_max_batches}"


def decisive(config: dict[str, Any]) -> dict[str, Any]:
    """A run config's dict without what only decides its speed and place (``train.num_threads``,
    ``train.device``)."""
    train = {key: value for key, value in config["train"].items() if key not in ("num_threads", "device")}
    return {**config, "train": train}


def identity_key(identity: dict[str, Any]) -> str:
    return hashlib.sha256(json.dumps(identity, sort_keys=True).encode()).hexdigest()[:12]


def make_cell(suite: Suite, settings: dict[str, Any], seed: int, threads: int | None = None) -> Cell:
    """The cell of ``suite`` with the method's or ablation's ``settings`` and ``seed`` (the suite's own
    settings first, so a cell can override them), trained with ``threads`` (None: as the settings say)."""
    from rsdfm.baselines import register_baselines

    register_baselines()  # before the config, which may name one
    speed = [] if threads is None else [f"train.num_threads={threads}"]
    config = load_config(suite.config, [*overrides(suite.set), *overrides(settings), f"seed={seed}", *speed])
    return Cell(config)


def run_cell(
    cell: Cell,
    data: Path,
    out: Path,
    eval_max_batches: int | None,
    wire: tuple[WireChoice, ...] = (WireChoice(),),
    progress: bool = True,
    late: bool = False,
    setting: dict[str, Any] | None = None,
    read_only: bool = False,
) -> dict[str, dict[str, Any]] | None:
    """Train ``cell`` (resuming its run, or not at all if it finished) and evaluate its last checkpoint
    with each wire setting into the folder of ``eval_max_batches`` (:func:`evaluations_dir`:
    ``eval-<wire>.json``; ``late``: as late collaboration, ``eval-late-<wire>.json``; ``setting``: with
    these config keys changed at evaluation, ``eval-<wire>-<key>=<value>.json``); returns ``{wire label:
    eval result}``, each read back if already written. ``read_only``: train and evaluate nothing; None
    unless every result was written before."""
    identity = cell.identity(data)
    directory = out / "cells" / identity_key(identity)
    paths = evaluation_files(directory, eval_max_batches, wire, late, setting)

    def read_back() -> dict[str, dict[str, Any]]:
        return {label: json.loads(path.read_text()) for label, path in paths.items()}

    if all(path.is_file() for path in paths.values()):
        return read_back()  # finished: no lock to take
    if read_only:
        return None
    # One process at a time trains and evaluates a cell: parts run side by side share cells (rsdfm,
    # the ablation's gbg+hlfdc, the default window, the wire choices), and the one that waited reads back.
    with exclusive(directory / ".lock"):
        if not all(path.is_file() for path in paths.values()):
            last = directory / "checkpoints" / "last.pt"
            if not (directory / "cell.json").is_file():
                write_json(directory / "cell.json", identity)
            _train(cell.config, data, directory, resume=last.is_file(), progress=progress)
            for choice in wire:
                path = paths[choice.label]
                if not path.is_file():
                    write_json(path, _evaluate(last, data, eval_max_batches, choice, progress, late, setting))
        return read_back()


def evaluation_files(
    directory: Path,
    eval_max_batches: int | None,
    wire: tuple[WireChoice, ...],
    late: bool,
    setting: dict[str, Any] | None,
) -> dict[str, Path]:
    """``{wire label: path}`` of the eval JSONs of the cell in ``directory`` that :func:`run_cell` writes
    for these arguments."""
    evaluations = evaluations_dir(directory, eval_max_batches)
    prefix = "eval-late-" if late else "eval-"
    suffix = "".join(f"-{key}={value}" for key, value in (setting or {}).items())
    return {choice.label: evaluations / f"{prefix}{choice.label}{suffix}.json" for choice in wire}


def evaluated_config(config: RunConfig, setting: dict[str, Any] | None) -> RunConfig:
    """``config`` with the config keys of an evaluation's ``setting`` changed (a bad key or value: a
    one-line UsageError)."""
    from rsdfm.config import config_from_dict
    from rsdfm.config_base import apply_overrides

    if not setting:
        return config
    return config_from_dict(apply_overrides(config.to_dict(), overrides(setting)))


def _train(config: RunConfig, data: Path, directory: Path, resume: bool, progress: bool) -> None:
    from rsdfm.train.trainer import train

    train(config, data, directory, resume=resume, progress=progress)


def _evaluate(
    checkpoint: Path,
    data: Path,
    max_batches: int | None,
    wire: WireChoice,
    progress: bool,
    late: bool,
    setting: dict[str, Any] | None,
) -> dict[str, Any]:
    """The eval JSON of ``checkpoint`` on the val split, its messages encoded as ``wire`` says (``late``:
    the checkpoint's model alone on every UAV, its results merged by late collaboration; ``setting``:
    config keys of the model changed for the evaluation, its weights the same)."""
    from rsdfm.baselines import model_from_any_checkpoint
    from rsdfm.baselines.late import LateCollaboration
    from rsdfm.data import Batch, make_dataset
    from rsdfm.models import build_model
    from rsdfm.models.exchange import CrateExchange
    from rsdfm.train.device import resolve_device
    from rsdfm.train.evaluation import evaluate
    from rsdfm.train.trainer import make_loader

    model, config, saved = model_from_any_checkpoint(checkpoint)
    if setting:
        config = evaluated_config(config, setting)
        weights = model.state_dict()
        model = build_model(config).eval()
        model.load_state_dict(weights)
    model = model.to(resolve_device(config))
    loader = make_loader(
        make_dataset(config, data, SPLIT), config.replace(train=config.train.replace(batch_size=1))
    )

    def exchange_of(batch: Batch) -> CrateExchange:
        return CrateExchange(batch.altitude, quant=wire.quant, zstd_level=wire.zstd_level)

    result = evaluate(
        model,
        loader,
        config,
        progress=progress,
        max_batches=max_batches,
        exchange_of=exchange_of,
        run_modes=LateCollaboration(model) if late else None,
        per_scene=True,
    )
    result["wire"] = wire.to_dict()
    if setting:
        result["setting"] = setting
    result["training"] = {key: saved[key] for key in ("step", "train_seconds") if key in saved}
    return result
