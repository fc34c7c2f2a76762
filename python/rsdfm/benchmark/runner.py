"""Run a suite's cells and gather their results into the ``benchmark.json`` document.

``benchmark.json``::

    {"suite": ..., "config": ..., "data": ..., "set": {...}, "seeds": [...], "eval_max_batches": ...,
     "methods":  {name: RESULT},                   # Tables I–III
     "ablation": {name: RESULT},                   # Table IV
     "window":   {"M": RESULT},                    # Table V
     "wire":     {"f32" | "int8+zstd3" | ...: RESULT},   # Table VI (the rsdfm model, first seed)
     "sweep":    {method: {"key": KEY, "values": {str(value): RESULT}}}}   # its cell, KEY set at eval

    RESULT = {"bytes_per_message", "transmission_ratio", "long": {...}, "short": {...},
              "seeds": [...], "runs": [{"seed", "cell", "step", "train_seconds", "long", "short"}]}

``long``/``short`` are shaped like ``rsdfm eval``'s (``mAP``, ``mATE``, ``mASE``, ``mAOE``, ``seg``,
``pred``), the mean over the seeds. ``bytes_per_message`` is the mean encoded bytes one sender puts on one
link per frame (every round and handshake included; 0 for a model that works alone) and
``transmission_ratio`` that over the fp32 full BEV's bytes.
"""

from __future__ import annotations

import json
import statistics
from collections.abc import Iterable
from pathlib import Path
from typing import Any

from rsdfm.benchmark.cells import make_cell, run_cell
from rsdfm.benchmark.suite import Suite, WireChoice
from rsdfm.errors import UsageError

SECTIONS = ("ablation", "window", "wire", "sweep")
DEFAULT_WIRE = WireChoice()


def run_suite(
    suite: Suite,
    data: Path,
    out: Path,
    only: Iterable[str] | None = None,
    previous: dict[str, Any] | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """Run (or read back) the cells of ``suite`` named by ``only`` (method names and the sections
    ``ablation``, ``window``, ``wire``; None: all) and return the document, ``previous`` results of the
    parts not run kept."""
    names = set(suite.methods) | set(SECTIONS)
    selected = names if only is None else set(only)
    unknown = sorted(selected - names)
    if unknown:
        raise UsageError(
            f"--only {', '.join(unknown)}: not in suite {suite.name} ({', '.join(sorted(names))})"
        )
    document: dict[str, Any] = {
        "suite": suite.name,
        "config": suite.config,
        "data": str(data),
        "set": suite.set,
        "seeds": list(suite.seeds),
        "eval_max_batches": suite.eval_max_batches,
        **{part: dict((previous or {}).get(part, {})) for part in ("methods", *SECTIONS)},
    }

    def run(
        settings: dict[str, Any],
        seeds: Iterable[int],
        wire: tuple[WireChoice, ...] = (DEFAULT_WIRE,),
        late: bool = False,
        setting: dict[str, Any] | None = None,
    ):
        runs = []
        for seed in seeds:
            cell = make_cell(suite, settings, seed)
            key = cell.key(data, suite.eval_max_batches)
            result = run_cell(cell, data, out, suite.eval_max_batches, wire, progress, late, setting)
            runs.append((seed, key, result))
        return runs

    rsdfm = suite.methods["rsdfm"]
    for name, entry in suite.methods.items():
        if name in selected:
            runs = run(entry.set, entry.seeds or suite.seeds, late=entry.collaboration == "late")
            document["methods"][name] = summarise(runs, DEFAULT_WIRE.label, entry.mode)
            if entry.withheld:
                document["methods"][entry.withheld] = summarise(runs, DEFAULT_WIRE.label, "no_collab")
    if "ablation" in selected:
        for name, settings in suite.ablation.items():
            document["ablation"][name] = summarise(
                run(settings, suite.seeds[:1]), DEFAULT_WIRE.label, "rsdfm"
            )
    if "window" in selected:
        for window in suite.windows:
            runs = run({**rsdfm.set, "model.hlfdc.window": window}, suite.seeds[:1])
            document["window"][str(window)] = summarise(runs, DEFAULT_WIRE.label, "rsdfm")
    if "wire" in selected and suite.wire:
        choices = (DEFAULT_WIRE, *(c for c in suite.wire if c != DEFAULT_WIRE))
        runs = run(rsdfm.set, suite.seeds[:1], choices)
        for choice in suite.wire:
            document["wire"][choice.label] = summarise(runs, choice.label, "rsdfm")
    if "sweep" in selected:
        for name, settings in suite.sweeps.items():
            ((key, values),) = settings.items()
            entry = suite.methods[name]
            document["sweep"][name] = {
                "key": key,
                "values": {
                    str(value): summarise(
                        run(entry.set, (entry.seeds or suite.seeds)[:1], setting={key: value}),
                        DEFAULT_WIRE.label,
                        entry.mode,
                    )
                    for value in values
                },
            }
    return document


def summarise(runs: list[tuple[int, str, dict[str, dict[str, Any]]]], wire: str, mode: str) -> dict[str, Any]:
    """One method's RESULT (see the module docstring) from its cells' eval results under ``wire``,
    scored in ``mode``."""
    evaluations = [(seed, key, results[wire]) for seed, key, results in runs]
    alone = mode == "no_collab"
    byte_counts = [0.0 if alone else result["bytes_per_message"] or 0.0 for _, _, result in evaluations]
    full_bev = evaluations[0][2]["full_bev_fp32_bytes"]
    bytes_per_message = statistics.fmean(byte_counts)
    return {
        "bytes_per_message": bytes_per_message,
        "transmission_ratio": bytes_per_message / full_bev,
        **{
            scope: mean_metrics([r["methods"][mode][scope] for _, _, r in evaluations])
            for scope in ("long", "short")
        },
        "seeds": [seed for seed, _, _ in evaluations],
        "runs": [
            {
                "seed": seed,
                "cell": key,
                **result.get("training", {}),
                "long": result["methods"][mode]["long"],
                "short": result["methods"][mode]["short"],
            }
            for seed, key, result in evaluations
        ],
    }


def mean_metrics(values: list[Any]) -> Any:
    """The mean of same-shaped metric documents: numbers averaged, None if any run has None, nested
    mappings averaged key by key, anything else (e.g. the list of excluded classes) from the first."""
    first = values[0]
    if isinstance(first, dict):
        return {key: mean_metrics([value[key] for value in values]) for key in first}
    numeric = first is None or (isinstance(first, (int, float)) and not isinstance(first, bool))
    if not numeric:
        return first
    if any(value is None for value in values):
        return None
    return statistics.fmean(values)


def read_previous(path: Path) -> dict[str, Any] | None:
    """The ``benchmark.json`` a suite wrote before, if any (a part run keeps the others' results)."""
    if not path.is_file():
        return None
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError:
        raise UsageError(f"{path} is not JSON; move it away or choose another --out") from None
