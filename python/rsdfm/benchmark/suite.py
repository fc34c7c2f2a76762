"""A benchmark suite: which cells to train and evaluate, under which budget.

A suite file (``rsdfm/benchmark/suites/NAME.yaml`` or a path) reads::

    name: smoke
    config: tiny-tasks                 # the run config every cell starts from
    data: fixtures/airco-tiny          # the default --data
    set: {train.max_steps: 2}          # the budget and anything else every cell shares
    eval_max_batches: 2                # None: the whole split
    seeds: [0]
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
trained once).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any, Literal

from pydantic import Field, field_validator, model_validator

from rsdfm.config import WireQuant
from rsdfm.config_base import Section, read_yaml, validate

SUITE_DIR = Path(__file__).parent / "suites"


class MethodEntry(Section):
    """One method of Tables I–III.

    Attributes:
        set: config keys that make the method (``model.collaboration.method: v2vnet``).
        seeds: the seeds it is trained with (None: the suite's).
        mode: which of the evaluation's two modes is the method's result: ``rsdfm`` (its collaboration) or
            ``no_collab`` (a model that works alone).
        withheld: also report this cell's ``no_collab`` mode under that name (RS-DFM with its peers'
            messages withheld, which is not a model trained alone).
        collaboration: how the cell's model is evaluated: ``model``, with its own collaboration, or
            ``late``, each UAV's results merged by the ego (:mod:`rsdfm.baselines.late`; for a model
            trained alone, whose cell it then shares).
    """

    set: dict[str, Any] = Field(default_factory=dict)
    seeds: tuple[int, ...] | None = None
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
    seeds: tuple[int, ...] = (0,)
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
    def _some_seed(cls, seeds: tuple[int, ...]) -> tuple[int, ...]:
        if not seeds:
            raise ValueError("needs at least one seed")
        return seeds


def overrides(values: dict[str, Any]) -> list[str]:
    """``{key: value}`` as the ``KEY=VALUE`` overrides :func:`rsdfm.config.load_config` reads (values as
    YAML flow: JSON is YAML)."""
    import json

    return [f"{key}={json.dumps(value)}" for key, value in values.items()]


def load_suite(name_or_path: str, seeds: Sequence[int] | None = None) -> Suite:
    """The suite named ``name_or_path`` (a file in ``rsdfm/benchmark/suites`` or a YAML path), with its
    seeds and every method's own replaced by ``seeds`` if given; a bad file is a one-line UsageError."""
    suite = validate(Suite, read_yaml(name_or_path, SUITE_DIR))
    if seeds is None:
        return suite
    methods = {name: entry.model_copy(update={"seeds": None}) for name, entry in suite.methods.items()}
    return suite.model_copy(update={"seeds": tuple(seeds), "methods": methods})
