"""A benchmark suite: which cells to train and evaluate, under which budget.

A suite file (``rsdfm/benchmark/suites/NAME.yaml`` or a path) reads::

    name: smoke
    config: tiny-tasks                 # the run config every cell starts from
    data: fixtures/airco-tiny          # the default --data
    set: {train.max_steps: 2}          # the budget and anything else every cell shares
    eval_max_batches: 2                # None: the whole split
    seeds: [0, 1, 2]                   # every row and section, declared before any cell runs (≥ 3)
    methods:                           # Tables I–III
      rsdfm: {}
      v2vnet: {set: {model.collaboration.method: v2vnet}}
      no_collab: {set: {train.collaborative: false}, mode: no_collab}
      late: {set: {train.collaborative: false}, collaboration: late}
    ablation: {gbg+hlfdc: {}, lss: {model.gbg.depth_bins: absolute, model.collaboration.hlfdc.enabled: false}}
    windows: [1, 3]                    # Table V: model.collaboration.hlfdc.window
    wire: [{quant: f32}, {quant: int8, zstd_level: 3}]   # Table VI, on the rsdfm cell
    sweeps:                            # a method's cell evaluated over one setting (the bandwidth curve)
      where2comm: {model.collaboration.threshold: [0.01, 0.1]}

Cells with the same resolved config and seed are one cell (``rsdfm`` and the ablation's full model are
trained once). Every row of every table is trained with the suite's seeds, at least :data:`MIN_SEEDS`, so
that each row has a spread and each comparison with RS-DFM is paired seed by seed
(:mod:`rsdfm.benchmark.statistics`); ``--seeds`` adds seeds to every row (:func:`load_suite`).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any, Literal

from pydantic import Field, field_validator, model_validator

from rsdfm.config import WireQuant
from rsdfm.config_base import Section, read_yaml, validate

SUITE_DIR = Path(__file__).parent / "suites"
#: The fewest seeds a suite declares: a mean ± sd and a bootstrap over seeds need more than two.
MIN_SEEDS = 3


class MethodEntry(Section):
    """One method of Tables I–III.

    Attributes:
        set: config keys that make the method (``model.collaboration.method: v2vnet``).
        mode: which of the evaluation's two modes is the method's result: ``rsdfm`` (its collaboration) or
            ``no_collab`` (a model that works alone).
        withheld: also report this cell's ``no_collab`` mode under that name (RS-DFM with its peers'
            messages withheld, which is not a model trained alone).
        collaboration: how the cell's model is evaluated: ``model``, with its own collaboration, or
            ``late``, each UAV's results merged by the ego (:mod:`rsdfm.baselines.late`; for a model
            trained alone, whose cell it then shares).
    """

    set: dict[str, Any] = Field(default_factory=dict)
    mode: Literal["rsdfm", "no_collab"] = "rsdfm"
    withheld: str | None = None
    collaboration: Literal["model", "late"] = "model"


class WireChoice(Section):
    """One wire setting of Table VI, applied to the ``rsdfm`` cell's model at evaluation time."""

    quant: WireQuant = "f32"
    zstd_level: int = Field(0, ge=0, le=22)

    @property
    def label(self) -> str:
        return f"{self.quant}+zstd{self.zstd_level}" if self.zstd_level else self.quant


#: method → {config key: values}: the method's first cell evaluated with the key set to each value.
Sweeps = dict[str, dict[str, tuple[Any, ...]]]


class Suite(Section):
    """A benchmark suite (see the module docstring for the file)."""

    name: str
    config: str
    data: str | None = None
    set: dict[str, Any] = Field(default_factory=dict)
    eval_max_batches: int | None = Field(None, ge=1)
    seeds: tuple[int, ...]
    methods: dict[str, MethodEntry]
    ablation: dict[str, dict[str, Any]] = Field(default_factory=dict)
    windows: tuple[int, ...] = ()
    wire: tuple[WireChoice, ...] = ()
    sweeps: Sweeps = Field(default_factory=dict)

    @field_validator("methods")
    @classmethod
    def _has_rsdfm(cls, methods: dict[str, MethodEntry]) -> dict[str, MethodEntry]:
        if "rsdfm" not in methods:
            raise ValueError("a suite needs the rsdfm method (the wire and window cells are built on it)")
        return methods

    @field_validator("sweeps")
    @classmethod
    def _one_setting_each(
        cls, sweeps: dict[str, dict[str, tuple[Any, ...]]]
    ) -> dict[str, dict[str, tuple[Any, ...]]]:
        for method, settings in sweeps.items():
            if len(settings) != 1 or not next(iter(settings.values())):
                raise ValueError(f"sweep of {method}: one setting with at least one value, got {settings}")
        return sweeps

    @model_validator(mode="after")
    def _sweeps_of_methods(self) -> Suite:
        unknown = sorted(set(self.sweeps) - set(self.methods))
        if unknown:
            raise ValueError(f"sweeps of methods not in the suite: {', '.join(unknown)}")
        return self

    @model_validator(mode="after")
    def _rows_named_once(self) -> Suite:
        withheld = [entry.withheld for entry in self.methods.values() if entry.withheld]
        taken = sorted(name for name in set(withheld) if name in self.methods or withheld.count(name) > 1)
        if taken:
            raise ValueError(f"withheld names already rows of Tables I–III: {', '.join(taken)}")
        return self

    @field_validator("seeds")
    @classmethod
    def _enough_seeds(cls, seeds: tuple[int, ...]) -> tuple[int, ...]:
        if len(set(seeds)) != len(seeds):
            raise ValueError(f"seeds repeat: {list(seeds)}")
        if len(seeds) < MIN_SEEDS:
            raise ValueError(f"needs at least {MIN_SEEDS} seeds (the same for every row), got {list(seeds)}")
        return seeds


def overrides(values: dict[str, Any]) -> list[str]:
    """``{key: value}`` as the ``KEY=VALUE`` overrides :func:`rsdfm.config.load_config` reads (values as
    YAML flow: JSON is YAML)."""
    import json

    return [f"{key}={json.dumps(value)}" for key, value in values.items()]


def load_suite(name_or_path: str, seeds: Sequence[int] = ()) -> Suite:
    """The suite named ``name_or_path`` (a file in ``rsdfm/benchmark/suites`` or a YAML path), with
    ``seeds`` added after its own (those it declares already are not repeated): every row gets them; a
    bad file is a one-line UsageError."""
    suite = validate(Suite, read_yaml(name_or_path, SUITE_DIR))
    added = tuple(dict.fromkeys(seed for seed in seeds if seed not in suite.seeds))
    return suite.model_copy(update={"seeds": suite.seeds + added})
