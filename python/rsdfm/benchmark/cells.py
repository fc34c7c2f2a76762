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
(``--threads``). A newer rsdfm that resolves the same cell to another key (config keys added since, or
the identity's own layout changed) moves the cell whose saved identity, read by it, is the same to that
key, not retrained.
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
from rsdfm.data.dataset import SPLITS_FILE
from rsdfm.errors import UsageError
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
    """A run config's dict without what only decides its speed (``train.num_threads``)."""
    train = {key: value for key, value in config["train"].items() if key != "num_threads"}
    return {**config, "train": train}


def identity_key(identity: dict[str, Any]) -> str:
    return hashlib.sha256(json.dumps(identity, sort_keys=True).encode()).hexdigest()[:12]


def same_data(saved_data: dict[str, Any], data: Path, saved_at: float) -> bool:
    """Whether a saved cell's dataset identity is ``data``'s. One saved before the tables' digest (name
    and split file only) is taken to be ``data`` when both match, as its key took it then, unless a table
    of ``data`` was written after the cell was (``saved_at``, its ``cell.json``'s time): a dataset
    simulated again into the same folder keeps its scene names."""
    if "tables_sha256" in saved_data:
        return saved_data == data_identity(data)
    splits = (data / SPLITS_FILE).read_bytes() if (data / SPLITS_FILE).is_file() else b""
    if saved_data != {"name": data.resolve().name, "splits_sha256": hashlib.sha256(splits).hexdigest()}:
        return False
    return all(path.stat().st_mtime <= saved_at for path in data.glob("v1.0-*/*.json"))


def adopt_upgraded_cell(
    cells: Path, identity: dict[str, Any], data: Path, eval_max_batches: int | None
) -> Path | None:
    """The cell directory of ``identity`` (of a cell on ``data``) under ``cells``, moved there from the
    key an older rsdfm gave it if there is one: a cell whose ``cell.json`` config, resolved by this rsdfm
    (keys added since take their defaults), is this identity's, on the same dataset (:func:`same_data`),
    and not in use (its lock free). The evaluations of a cell from before they had folders of their own go
    into the folder of the bound its identity names; of two such cells, the one evaluated with
    ``eval_max_batches`` is taken. The cell is rewritten in place and renamed last, so an interrupted move
    is finished by the next call. None if there is none."""
    from rsdfm.config import config_from_dict

    target = cells / identity_key(identity)
    candidates = []
    for saved in sorted(cells.glob("*/cell.json")):
        try:
            old = json.loads(saved.read_text())
            config = decisive(config_from_dict(old["config"]).to_dict())
            saved_data = old["data"]
        except (UsageError, json.JSONDecodeError, KeyError, TypeError):
            continue  # a cell this rsdfm cannot read is not this cell
        if config == identity["config"] and same_data(saved_data, data, saved.stat().st_mtime):
            other_bound = old.get("eval", {}).get("max_batches", eval_max_batches) != eval_max_batches
            candidates.append((other_bound, saved.parent, old))
    if not candidates:
        return None
    with exclusive(cells.parent / ".adopt.lock"):
        if target.exists():  # moved by another process meanwhile
            return target
        for _, old_cell, old in sorted(candidates, key=lambda candidate: candidate[0]):
            if not old_cell.is_dir():
                continue  # moved to another key by another process meanwhile
            with exclusive(old_cell / ".lock", wait=False) as free:
                if free:
                    upgrade_in_place(old_cell, old, identity)
                    old_cell.rename(target)
                    return target
    return None


def upgrade_in_place(cell: Path, old: dict[str, Any], identity: dict[str, Any]) -> None:
    """Rewrites a cell saved with identity ``old`` as one of ``identity``: its evaluations into the
    folder of their bound if they lay beside its checkpoints, the old identity kept as
    ``upgraded-from.json``, then ``cell.json``. Each step can be repeated."""
    if "eval" in old:
        evaluations = evaluations_dir(cell, old["eval"]["max_batches"])
        evaluations.mkdir(exist_ok=True)
        for path in cell.glob("eval-*.json"):
            path.rename(evaluations / path.name)
    if old != identity:
        write_json(cell / "upgraded-from.json", old)
        write_json(cell / "cell.json", identity)


def make_cell(suite: Suite, settings: dict[str, Any], seed: int, threads: int | None = None) -> Cell:
    """The cell of ``suite`` with the method's or ablation's ``settings`` and ``seed`` (the suite's own
    settings first, so a cell can override them), trained with ``threads`` (None: as the settings say)."""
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
    eval result}``, each read back if already written. ``read_only``: train and evaluate nothing (a cell
    an older rsdfm saved is still moved to its key); None unless every result was written before."""
    identity = cell.identity(data)
    directory = out / "cells" / identity_key(identity)
    if not directory.is_dir():
        directory = adopt_upgraded_cell(out / "cells", identity, data, eval_max_batches) or directory
    evaluations = evaluations_dir(directory, eval_max_batches)
    prefix = "eval-late-" if late else "eval-"
    suffix = "".join(f"-{key}={value}" for key, value in (setting or {}).items())
    paths = {choice.label: evaluations / f"{prefix}{choice.label}{suffix}.json" for choice in wire}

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
    from rsdfm.train.evaluation import evaluate
    from rsdfm.train.trainer import make_loader

    model, config, saved = model_from_any_checkpoint(checkpoint)
    if setting:
        config = evaluated_config(config, setting)
        weights = model.state_dict()
        model = build_model(config).eval()
        model.load_state_dict(weights)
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
    )
    result["wire"] = wire.to_dict()
    if setting:
        result["setting"] = setting
    result["training"] = {key: saved[key] for key in ("step", "train_seconds") if key in saved}
    return result
