"""The statistics of a ``benchmark.json`` document: mean ± sd over seeds, a bootstrap interval over val
scenes × seeds, the paired difference of every row with RS-DFM, and each cell's plateau.

- ``sd``: the sample standard deviation (n − 1) over a row's seeds of each score (None with one seed).
- ``ci95``: the 2.5 and 97.5 percentiles of :data:`REPLICATES` bootstrap replicates. A replicate draws
  the val scenes with replacement (as many as there are) and the row's seeds with replacement; its value
  is the mean over the drawn seeds of the *pooled* metric recomputed over the drawn scenes, copies
  counted as often as drawn. Not a mean of per-scene scores, which would weigh a scene with two objects
  as one with fifty. Segmentation and prediction add the drawn scenes' panoptic counts and divide once
  (exactly the evaluation's pooling). Detection adds the drawn scenes' predictions and true positives per
  score bin (:func:`~rsdfm.metrics.detection.binned_record`: the greedy matching never crosses frames, so
  a scene's TPs are its own) and recomputes each class's AP from the pooled curve and mAP over the
  classes with GT in the draw: the evaluation's mAP up to ties within a score bin (within 1e-3 on the
  test data; the row's point estimate stays the evaluation's exact number). The TP errors (mATE, mASE,
  mAOE) get an ``sd`` only. The scene records are those of each run's eval JSON (``per_scene``, written
  by :func:`rsdfm.train.evaluation.evaluate`); a run without them leaves its row's interval None.
- ``paired_vs_rsdfm``: per score, ``mean`` (the mean over the seeds both rows have of the row's score
  minus RS-DFM's, seed by seed) and ``ci95``, from the same replicates: in each, the same seeds and the
  same scenes for both rows, so what the two share (a hard scene, a lucky seed) cancels. An interval that
  holds 0 is "not distinguishable" (:func:`verdict`).
- ``convergence`` of each run: its validation curve (``log.csv``) and whether it is flat at its end:
  the last :data:`PLATEAU_POINTS` validation points of every score within ±:data:`PLATEAU_TOLERANCE` of
  their mean; the least-squares slope over them (per 1,000 steps, relative to their mean) beside it.

Every figure has the nested shape of the row's ``long``/``short`` (``mAP``, ``seg.PQ``, …).
"""

from __future__ import annotations

import csv
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from rsdfm.metrics.detection import THRESHOLDS, binned_average_precisions
from rsdfm.metrics.segmentation import PanopticCounts

#: The replicates of every bootstrap, and the seed of their draws (the document is reproducible).
REPLICATES = 1000
BOOTSTRAP_SEED = 0
#: The figures with statistics: task → keys (detection's at the top level of a scope).
STATISTIC_KEYS: dict[str, tuple[str, ...]] = {
    "det": ("mAP", "mATE", "mASE", "mAOE"),
    "seg": ("IoU", "PQ", "SQ", "RQ"),
    "pred": ("IoU", "VPQ"),
}
SCOPES = ("long", "short")
PLATEAU_POINTS = 3
PLATEAU_TOLERANCE = 0.05
#: The validation scores of ``log.csv`` (``val_<mode>_<score>``) a plateau is judged on.
VAL_SCORES = ("mAP", "PQ", "VPQ")

Figure = tuple[str, str]  # (task, key)
Scores = dict[Figure, float | None]


def figures(scope: dict[str, Any]) -> Scores:
    """The :data:`STATISTIC_KEYS` figures a ``long``/``short`` object holds, flat."""
    found: Scores = {}
    for task, keys in STATISTIC_KEYS.items():
        values = scope if task == "det" else scope.get(task)
        if values is not None:
            found.update({(task, key): values.get(key) for key in keys if key in values})
    return found


def nested(values: dict[Figure, Any]) -> dict[str, Any]:
    """Flat ``{(task, key): value}`` in the shape of a ``long``/``short`` object."""
    shaped: dict[str, Any] = {}
    for (task, key), value in values.items():
        (shaped if task == "det" else shaped.setdefault(task, {}))[key] = value
    return shaped


def sample_sd(values: list[float | None]) -> float | None:
    """The sample standard deviation (n − 1); None for fewer than two values or any undefined one."""
    if len(values) < 2 or any(value is None for value in values):
        return None
    return float(np.std(np.asarray(values, float), ddof=1))


@dataclass(frozen=True)
class SceneState:
    """One run's per-scene metric state in one scope, over the scenes ``scenes`` (sorted).

    Attributes:
        detections: per class, ``(count [S, bins], tp [T, S, bins], num_gt [S])``: each scene's
            predictions and true positives (per threshold) per score bin, the bins every scene of the run
            occupies, from the highest score down.
        counts: per task (``seg``, ``pred``), each :class:`PanopticCounts` field stacked ``[S, C]``.
    """

    scenes: tuple[str, ...]
    detections: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]]
    counts: dict[str, dict[str, np.ndarray]]

    @classmethod
    def of(cls, records: dict[str, dict[str, Any]]) -> SceneState:
        """From ``per_scene.<mode>.<scope>`` of an eval JSON: ``{scene: {"det", "seg", "pred"}}``."""
        scenes = tuple(sorted(records))
        classes = list(records[scenes[0]]["det"]) if scenes else []
        detections = {}
        for name in classes:
            scene_records = [records[scene]["det"][name] for scene in scenes]
            bins = np.unique(np.concatenate([np.asarray(r["bins"], np.int64) for r in scene_records]))[::-1]
            count = np.zeros((len(scenes), len(bins)))
            tp = np.zeros((len(THRESHOLDS), len(scenes), len(bins)))
            for s, record in enumerate(scene_records):
                columns = len(bins) - 1 - np.searchsorted(bins[::-1], np.asarray(record["bins"], np.int64))
                count[s, columns] = record["count"]
                tp[:, s, columns] = np.asarray(record["tp"], float).reshape(len(THRESHOLDS), -1)
            num_gt = np.array([record["num_gt"] for record in scene_records], float)
            detections[name] = (count, tp, num_gt)
        tasks: list[str] = [task for task in ("seg", "pred") if scenes and task in records[scenes[0]]]
        counts = {
            task: {
                field: np.array([records[scene][task][field] for scene in scenes], float)
                for field in PanopticCounts.FIELDS
            }
            for task in tasks
        }
        return cls(scenes, detections, counts)

    def scores(self, copies: np.ndarray) -> dict[Figure, np.ndarray]:
        """The pooled figures ``[R]`` over each of ``R`` multisets of scenes, the ``r``-th holding scene
        ``s`` ``copies[r, s]`` times: ``mAP`` (classes without GT in a multiset left out; NaN if none
        has any), and the panoptic figures of ``seg`` and ``pred``."""
        copies = np.asarray(copies, float)
        found: dict[Figure, np.ndarray] = {}
        if self.detections:
            aps = np.stack(
                [
                    np.mean(
                        [
                            binned_average_precisions(copies @ count, copies @ row, copies @ num_gt)
                            for row in tp
                        ],
                        axis=0,
                    )
                    for count, tp, num_gt in self.detections.values()
                ]
            )  # [classes, R], NaN for a class without GT in a draw
            defined = ~np.isnan(aps).all(axis=0)
            mean_ap = np.full(len(copies), np.nan)
            mean_ap[defined] = np.nanmean(aps[:, defined], axis=0)
            found["det", "mAP"] = mean_ap
        for task, fields in self.counts.items():
            counts = PanopticCounts(fields["intersection"].shape[1])
            for field, stacked in fields.items():
                setattr(counts, field, copies @ stacked)
            panoptic = counts.scores()
            for key in STATISTIC_KEYS[task]:
                found[task, key] = panoptic["PQ" if key == "VPQ" else key].mean(axis=-1)
        return found


@dataclass(frozen=True)
class RowState:
    """The per-scene states of a row's runs: seed → scope → :class:`SceneState`."""

    runs: dict[int, dict[str, SceneState]]

    @classmethod
    def read(cls, result: dict[str, Any], out: Path) -> RowState | None:
        """From the eval JSON of each run of ``result`` (paths relative to ``out``); None if a run has
        none or its file holds no per-scene records."""
        runs = {}
        for run in result["runs"]:
            path = out / run["evaluation"] if "evaluation" in run else None
            if path is None or not path.is_file():
                return None
            per_scene = json.loads(path.read_text()).get("per_scene")
            if per_scene is None:
                return None
            runs[run["seed"]] = {scope: SceneState.of(per_scene[run["mode"]][scope]) for scope in SCOPES}
        return cls(runs)

    @property
    def scenes(self) -> tuple[str, ...]:
        return next(iter(self.runs.values()))["long"].scenes


def scene_draws(n_scenes: int) -> np.ndarray:
    """``[REPLICATES, S]``: how often each of ``n_scenes`` scenes is drawn in each replicate (the same for
    every row of a document: its rows share the val split)."""
    rng = np.random.default_rng([BOOTSTRAP_SEED, n_scenes])
    draws = rng.integers(n_scenes, size=(REPLICATES, n_scenes))
    return np.stack([np.bincount(draw, minlength=n_scenes) for draw in draws])


def seed_draws(n_seeds: int) -> np.ndarray:
    """``[REPLICATES, n_seeds]``: the indices of the seeds drawn with replacement in each replicate."""
    return np.random.default_rng([BOOTSTRAP_SEED, 1, n_seeds]).integers(n_seeds, size=(REPLICATES, n_seeds))


#: Per scope and figure, the figure of each seed (row, in the row's seed order) in each replicate
#: (column), NaN where undefined: ``[seeds, REPLICATES]``.
ReplicateScores = dict[str, dict[Figure, np.ndarray]]


def replicate_scores(row: RowState, copies: np.ndarray) -> ReplicateScores:
    """Every run's pooled figures over every replicate's scenes ``copies`` ``[REPLICATES, S]``."""
    seeds = sorted(row.runs)
    found: ReplicateScores = {}
    for scope in SCOPES:
        per_seed = [row.runs[seed][scope].scores(copies) for seed in seeds]
        found[scope] = {key: np.stack([scores[key] for scores in per_seed]) for key in per_seed[0]}
    return found


def interval(values: np.ndarray) -> list[float] | None:
    """The 2.5 and 97.5 percentiles of replicate values ``[REPLICATES]`` (None if any is undefined)."""
    if np.isnan(values).any():
        return None
    low, high = np.percentile(values, [2.5, 97.5])
    return [float(low), float(high)]


def seed_mean(scores: np.ndarray, drawn: np.ndarray) -> np.ndarray:
    """``[REPLICATES]``: each replicate's mean over its drawn seeds ``drawn`` ``[REPLICATES, n]`` (indices
    into the rows of ``scores`` ``[seeds, REPLICATES]``)."""
    return scores[drawn, np.arange(len(drawn))[:, None]].mean(axis=1)


def run_figures(result: dict[str, Any], scope: str) -> dict[int, Scores]:
    """seed → the figures of that run of ``result`` in ``scope`` (the numbers of its eval JSON)."""
    return {run["seed"]: figures(run[scope]) for run in result["runs"]}


def spread(result: dict[str, Any]) -> dict[str, Any]:
    """``{scope: nested sd}`` over the runs of ``result``."""
    sd = {}
    for scope in SCOPES:
        runs = list(run_figures(result, scope).values())
        sd[scope] = nested({key: sample_sd([run.get(key) for run in runs]) for key in runs[0]})
    return sd


def paired_means(result: dict[str, Any], reference: dict[str, Any], seeds: list[int]) -> dict[str, Scores]:
    """``{scope: {figure: mean over seeds of result − reference}}``, None where either is undefined."""
    means: dict[str, Scores] = {}
    for scope in SCOPES:
        mine, theirs = run_figures(result, scope), run_figures(reference, scope)
        means[scope] = {}
        for key in mine[seeds[0]]:
            pairs = [(mine[seed].get(key), theirs[seed].get(key)) for seed in seeds]
            defined = all(a is not None and b is not None for a, b in pairs)
            means[scope][key] = float(np.mean([a - b for a, b in pairs])) if defined else None  # type: ignore[operator]
    return means


def bootstrap(
    result: dict[str, Any],
    row: RowState,
    mine: ReplicateScores,
    reference: tuple[dict[str, Any], RowState, ReplicateScores] | None,
) -> dict[str, Any]:
    """``ci95`` of ``result`` (its state ``row``, its :func:`replicate_scores` ``mine``) and, given
    RS-DFM's row (its result, state and replicate scores), ``paired_vs_rsdfm``; each figure nested as
    ``long``/``short``."""
    seeds = sorted(row.runs)
    drawn = seed_draws(len(seeds))
    ci95 = {
        scope: nested({key: interval(seed_mean(v, drawn)) for key, v in mine[scope].items()})
        for scope in SCOPES
    }
    found: dict[str, Any] = {"ci95": ci95}
    if reference is not None:
        their_result, their_row, theirs = reference
        common = [seed for seed in seeds if seed in their_row.runs]
        if common and their_row.scenes == row.scenes:
            both = seed_draws(len(common))
            mine_rows = [seeds.index(seed) for seed in common]
            their_seeds = sorted(their_row.runs)
            their_rows = [their_seeds.index(seed) for seed in common]
            means = paired_means(result, their_result, common)
            paired: dict[str, Any] = {"seeds": common}
            for scope in SCOPES:
                paired[scope] = nested(
                    {
                        key: {
                            "mean": means[scope].get(key),
                            "ci95": interval(
                                seed_mean(values[mine_rows] - theirs[scope][key][their_rows], both)
                            ),
                        }
                        for key, values in mine[scope].items()
                        if key in theirs[scope]
                    }
                )
            found["paired_vs_rsdfm"] = paired
    return found


def convergence(log: Path, mode: str) -> dict[str, Any] | None:
    """The validation curve of a run's ``log.csv`` in ``mode`` (``val_<mode>_<score>``) and whether it is
    flat at its end (see the module docstring); None without a log."""
    if not log.is_file():
        return None
    with log.open(newline="") as f:
        rows = list(csv.DictReader(f))
    columns = {
        score: f"val_{mode}_{score}" for score in VAL_SCORES if rows and f"val_{mode}_{score}" in rows[0]
    }
    points = [row for row in rows if any(row[column] for column in columns.values())]
    steps = np.array([int(row["step"]) for row in points], float)
    curve: dict[str, list[float]] = {"step": steps.astype(int).tolist()}
    spreads, slopes = {}, {}
    for score, column in columns.items():
        values = np.array([float(row[column]) for row in points])
        curve[score] = values.tolist()
        if len(points) < PLATEAU_POINTS:
            continue
        tail, tail_steps = values[-PLATEAU_POINTS:], steps[-PLATEAU_POINTS:]
        mean = float(tail.mean())
        deviation = float(np.abs(tail - mean).max())
        spreads[score] = deviation / abs(mean) if mean else (0.0 if deviation == 0 else float("inf"))
        slope = float(np.polyfit(tail_steps, tail, 1)[0]) * 1000 if np.ptp(tail_steps) else 0.0
        slopes[score] = slope / abs(mean) if mean else slope
    converged = len(points) >= PLATEAU_POINTS and all(
        value <= PLATEAU_TOLERANCE for value in spreads.values()
    )
    return {
        "converged": converged,
        "points": len(points),
        "spread": spreads,
        "slope_per_1k_steps": slopes,
        "curve": curve,
    }


def results_of(document: dict[str, Any]) -> list[dict[str, Any]]:
    """Every RESULT of a ``benchmark.json`` document: methods, ablation, windows, wire and sweeps."""
    sweeps = [result for sweep in document.get("sweep", {}).values() for result in sweep["values"].values()]
    parts = ("methods", "ablation", "window", "wire")
    return [result for part in parts for result in document.get(part, {}).values()] + sweeps


def add_statistics(document: dict[str, Any], out: Path) -> dict[str, Any]:
    """``document`` (of the benchmark directory ``out``) with ``sd``, ``ci95`` and ``paired_vs_rsdfm``
    beside every result's means (the row ``methods.rsdfm`` has no paired difference; a row whose runs
    have no per-scene records has None for both) and each run's ``convergence`` from its cell's log. A
    result whose ``bootstrap`` (its runs' and RS-DFM's evaluations, the replicates) is unchanged keeps
    its intervals: a part run recomputes only the rows it changed."""
    document = json.loads(json.dumps(document))  # a copy: the caller's stays as it was
    reference = document.get("methods", {}).get("rsdfm")
    # Rows scored from the same evaluations in the same mode (rsdfm, the ablation's full model, the
    # default window, the f32 wire) share their replicates.
    states: dict[str, tuple[RowState, ReplicateScores] | None] = {}

    def state_of(result: dict[str, Any]) -> tuple[RowState, ReplicateScores] | None:
        key = json.dumps([(run.get("evaluation"), run.get("mode")) for run in result["runs"]])
        if key not in states:
            row = RowState.read(result, out)
            states[key] = None if row is None else (row, replicate_scores(row, scene_draws(len(row.scenes))))
        return states[key]

    def drawn_from(result: dict[str, Any] | None) -> list[str | None]:
        return [run.get("evaluation") for run in result["runs"]] if result else []

    reference_runs = drawn_from(reference)
    theirs = None
    for result in results_of(document):
        result["sd"] = spread(result)
        for run in result["runs"]:
            run["convergence"] = convergence(
                out / "cells" / run["cell"] / "log.csv", run.get("mode", "rsdfm")
            )
        # What the intervals were drawn from: the same evaluations and replicates keep theirs.
        drawn = {"replicates": REPLICATES, "runs": drawn_from(result), "reference": reference_runs}
        if result.get("bootstrap") == drawn and "ci95" in result:
            continue
        result["bootstrap"] = drawn
        if theirs is None and reference is not None:
            theirs = state_of(reference)
        mine = state_of(result)
        if mine is None:
            result["ci95"] = result["paired_vs_rsdfm"] = None
            continue
        paired_with = None if result is reference or theirs is None else (reference, *theirs)
        found = bootstrap(result, *mine, paired_with)
        result["ci95"] = found["ci95"]
        result["paired_vs_rsdfm"] = found.get("paired_vs_rsdfm")
    return document


def verdict(paired: dict[str, Any] | None) -> str:
    """What a paired difference (``{"mean", "ci95"}``, row − RS-DFM) supports: ``"higher"`` or ``"lower"``
    where its interval excludes 0, ``"not distinguishable"`` where it holds 0, ``"n/a"`` without one."""
    if paired is None or paired.get("ci95") is None:
        return "n/a"
    low, high = paired["ci95"]
    return "higher" if low > 0 else "lower" if high < 0 else "not distinguishable"
