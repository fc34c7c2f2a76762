"""`rsdfm bench session`: one UAV agent's frame as a drone runs it, stage by stage, against real time.

A drone has one small computer and a keyframe every 500 ms; the target is sense + perceive ≤ 150 ms on
one thread (issue 13). The bench plays the session config's scene (the demo's by default: the shipped
``cpu`` checkpoint on ``fixtures/airco-tiny``, int8 + zstd on the wire) with one agent per UAV, as
``rsdfm demo`` does, and times the first UAV's agent: it senses its camera (encoder → GBG → HLFDC →
crate encode of its message and of its local BEV) and perceives the messages all its peers sent in the
same keyframe (crate decode → crate warp → fusion → heads → decoded boxes, and instances and their
future when the model has those heads). The peers' agents run too, untimed, to send those messages.

Every timed keyframe is new to the agent, as on a drone, so nothing keyed on a pose can hit (GBG's
pooling index cache; ``rsdfm eval``'s timing repeats one frame, where it does). The first keyframe is a
warm-up.

What runs is the session's own code, ``UavAgent.sense`` and ``UavAgent.perceive``, unchanged: a
:class:`StageClock` gives every moment of them to the innermost stage running. The stages are the
network's modules (forward hooks on the agent's own copy of the model) and the steps the agent names
itself (its ``stage``: GBG's index build, the crate's encode, decode and warps, the fusion, the
post-processor's decodings); what is in none of them (headers, tensor conversions, the perception's
arrays) is the phase's ``other``. So a frame's stages add up to its total exactly.
"""

from __future__ import annotations

import multiprocessing
import os
import platform
import statistics
import time
from collections import Counter
from collections.abc import Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass
from typing import Any

import torch
from torch import nn
from tqdm import tqdm

from rsdfm.data import Sample, make_dataset
from rsdfm.errors import InputError
from rsdfm.models.checkpoint import model_from_checkpoint
from rsdfm.models.message import uav_ids
from rsdfm.models.postprocess import untimed
from rsdfm.session.agent import UavAgent
from rsdfm.session.config import SessionConfig, resolve_path
from rsdfm.session.demo import scene_indices
from rsdfm.session.runner import stamp_ns_of

#: Sense + perceive of one agent on one thread must fit this (a keyframe every 500 ms).
TARGET_MS = 150.0
KEYFRAME_PERIOD_MS = 500.0
WARMUP_FRAMES = 1


@dataclass(frozen=True)
class Stage:
    """A part of an agent's frame: its phase (``sense`` or ``perceive``) and what it covers."""

    name: str
    phase: str
    covers: str


#: Every stage, in the order of a frame. Those of heads a model lacks never run and are left out.
STAGES = (
    Stage("encoder", "sense", "Swin encoder + neck"),
    Stage("gbg", "sense", "GBG: depth net, BEV pooling, BEV encoder"),
    Stage("gbg_index", "sense", "GBG: frustum and pooling index of the pose"),
    Stage("hlfdc", "sense", "HLFDC encoder"),
    Stage("encode", "sense", "crate encode: message + local BEV"),
    Stage("sense_other", "sense", "headers, tensor conversions"),
    Stage("decode", "perceive", "crate decode of the peers' messages"),
    Stage("warp", "perceive", "crate warps into the ego frame: peers', own past"),
    Stage("fuse", "perceive", "low-frequency upsampling + fusion"),
    Stage("det_head", "perceive", "detection head"),
    Stage("seg_head", "perceive", "instance segmentation head"),
    Stage("pred_head", "perceive", "prediction head"),
    Stage("det_decode", "perceive", "boxes from the heat map"),
    Stage("seg_decode", "perceive", "classes, instances from the centres"),
    Stage("pred_decode", "perceive", "future instances along the flow, tracks"),
    Stage("perceive_other", "perceive", "headers, histories, the perception's arrays"),
)
PHASES = ("sense", "perceive")
PHASE_OF = {stage.name: stage.phase for stage in STAGES}


class StageClock:
    """Exclusive wall time of nested stages: each moment goes to the innermost stage open at the time.

    Times are integer nanoseconds, so the stages of a span add up to the span exactly.
    """

    def __init__(self) -> None:
        self._open: list[str] = []
        self._since = 0
        self.spent: Counter[str] = Counter()
        self.entered: Counter[str] = Counter()

    def _charge(self) -> None:
        now = time.perf_counter_ns()
        if self._open:
            self.spent[self._open[-1]] += now - self._since
        self._since = now

    def enter(self, name: str) -> None:
        self._charge()
        self._open.append(name)
        self.entered[name] += 1

    def exit(self) -> None:
        self._charge()
        self._open.pop()

    @contextmanager
    def stage(self, name: str) -> Iterator[None]:
        self.enter(name)
        try:
            yield
        finally:
            self.exit()

    def take(self) -> tuple[Counter[str], Counter[str]]:
        """``(ns spent, times entered)`` per stage since the last call; starts afresh."""
        taken = self.spent, self.entered
        self.spent, self.entered = Counter(), Counter()
        return taken


# --- timing an agent ------------------------------------------------------------------------------


@contextmanager
def _hooked(module: nn.Module, name: str, clock: StageClock) -> Iterator[None]:
    """Every forward of ``module`` timed as stage ``name``."""
    entering = module.register_forward_pre_hook(lambda *_: clock.enter(name))
    leaving = module.register_forward_hook(lambda *_: clock.exit(), always_call=True)
    try:
        yield
    finally:
        entering.remove()
        leaving.remove()


#: The steps the agent names itself (its ``stage``), beside its modules' forwards.
NAMED_STAGES = ("gbg_index", "encode", "decode", "warp", "fuse", "det_decode", "seg_decode", "pred_decode")


@contextmanager
def instrumented(agent: UavAgent, clock: StageClock, peers: int) -> Iterator[set[str]]:
    """Time ``agent``'s stages on ``clock`` while inside; yields the stages that a frame with messages
    from ``peers`` peers must enter.

    Only the agent's own copy of the model is hooked, and only its own steps are named: the peers'
    agents, which sense outside the block, are timed by nothing.
    """
    model = agent.model
    heads = {"seg": model.instance_head, "pred": model.prediction_head}
    modules = {
        "encoder": model.encoder,
        "gbg": model.gbg,
        "hlfdc": model.collaboration.hlfdc,
        "det_head": model.head,
        "seg_head": heads["seg"],
        "pred_head": heads["pred"],
    }
    # The agent decodes instances with a segmentation head, and their future with a prediction head too;
    # it warps the peers' maps, and with a prediction head its own past ones.
    unused = {stage for stage, module in modules.items() if module is None}
    unused |= {"seg_decode"} if heads["seg"] is None else set()
    unused |= {"pred_decode"} if heads["seg"] is None or heads["pred"] is None else set()
    unused |= {"decode"} if peers == 0 else set()
    unused |= {"warp"} if peers == 0 and heads["pred"] is None else set()
    agent.stage = clock.stage
    try:
        with ExitStack() as stack:
            for stage, module in modules.items():
                if module is not None:
                    stack.enter_context(_hooked(module, stage, clock))
            yield {*modules, *NAMED_STAGES} - unused
    finally:
        agent.stage = untimed


def sense(agent: UavAgent, sample: Sample, view: int, seq: int) -> bytes:
    """``agent`` senses camera ``view`` of keyframe ``seq`` (``sample``); returns its message."""
    message, _ = agent.sense_sample(sample, view, seq=seq, stamp_ns=stamp_ns_of(sample))
    return message


def time_frame(
    agent: UavAgent, clock: StageClock, sample: Sample, view: int, seq: int, peer_messages: Sequence[bytes]
) -> Counter[str]:
    """One frame of ``agent``: it senses camera ``view`` of ``sample`` and perceives ``peer_messages``;
    returns the ns spent in each stage.

    Raises:
        RuntimeError: a stage the agent must run was never entered (the pipeline no longer calls what
            is timed), so its time would silently count as ``other``.
    """
    with instrumented(agent, clock, len(peer_messages)) as required:
        with clock.stage("sense_other"):
            sense(agent, sample, view, seq)
        with clock.stage("perceive_other"):
            agent.perceive(peer_messages)
    spent, entered = clock.take()
    missed = sorted(required - set(entered))
    if missed:
        raise RuntimeError(
            f"stages {missed} were never entered: the bench no longer times what the agent runs"
        )
    return spent


# --- the run ----------------------------------------------------------------------------------------


def _statistics(values_ns: Sequence[int]) -> dict[str, float]:
    ms = [v / 1e6 for v in values_ns]
    return {"median_ms": statistics.median(ms), "min_ms": min(ms), "mean_ms": statistics.fmean(ms)}


def measure(config: SessionConfig, threads: int, progress: bool = True) -> dict[str, Any]:
    """Play ``config.frames`` keyframes of the configured scene, the first a warm-up, and time the first
    UAV's agent on each of the others; returns the JSON-ready results.

    Runs in a fresh process (see :func:`run`): the crate's rayon pool reads ``RAYON_NUM_THREADS`` when
    it starts, on the crate's first parallel call.
    """
    os.environ["RAYON_NUM_THREADS"] = str(threads)
    torch.set_num_threads(threads)
    model, run_config, _ = model_from_checkpoint(resolve_path(config.checkpoint))
    dataset = make_dataset(run_config, resolve_path(config.data), config.split)
    indices = scene_indices(dataset, config)
    scene = dataset.scenes[dataset.index[indices[0]][0]].name
    if len(indices) < config.frames or len(indices) <= WARMUP_FRAMES:
        raise InputError(
            f"scene {scene} of {config.data} has {len(indices)} keyframes; the bench plays "
            f"{max(config.frames, WARMUP_FRAMES + 1)} ({WARMUP_FRAMES} warm-up)"
        )
    samples = [dataset[index] for index in indices]
    model.eval()
    ego, *peers = (
        UavAgent(uav, model, quant=config.quant, zstd_level=config.zstd_level)
        for uav in uav_ids(samples[0].images.shape[0])
    )
    clock = StageClock()
    frames = []
    load_before = os.getloadavg()[0]
    for seq, sample in enumerate(tqdm(samples, desc="bench session", unit="frame", disable=not progress)):
        # The peers (views 1…) sense first, untimed: the ego perceives what they sent this keyframe.
        messages = [sense(peer, sample, view, seq) for view, peer in enumerate(peers, start=1)]
        spent = time_frame(ego, clock, sample, 0, seq, messages)
        if seq >= WARMUP_FRAMES:
            frames.append((sample.sample_token, spent))
    load_after = os.getloadavg()[0]
    return {
        **summarise(frames),
        "target_ms": TARGET_MS,
        "keyframe_period_ms": KEYFRAME_PERIOD_MS,
        "workload": {
            "checkpoint": config.checkpoint,
            "config": run_config.name,
            "tasks": list(run_config.model.tasks),
            "data": config.data,
            "split": config.split,
            "scene": scene,
            "uav": ego.uav_id,
            "peers": len(peers),
            "quant": config.quant,
            "zstd_level": config.zstd_level,
            "warmup_frames": WARMUP_FRAMES,
            "image": list(samples[0].images.shape[-2:]),
            "bev": [model.grid.height, model.grid.width],
            "channels": run_config.model.channels,
        },
        "threads": {"torch": torch.get_num_threads(), "rayon": threads},
        "machine": {
            "cpu": platform.processor() or platform.machine(),
            "cpus_available": len(os.sched_getaffinity(0)),
            "load_average_1min": [load_before, load_after],
        },
        "versions": {"torch": torch.__version__, "python": platform.python_version()},
    }


def summarise(frames: Sequence[tuple[str, Counter[str]]]) -> dict[str, Any]:
    """Per frame and over the frames: each stage, each phase and the total, against the target.

    ``frames`` holds ``(sample token, ns per stage)`` of each timed frame.
    """
    ran = [stage for stage in STAGES if any(spent[stage.name] for _, spent in frames)]

    def phase_ns(spent: Counter[str], phase: str) -> int:
        return sum(spent[stage.name] for stage in ran if stage.phase == phase)

    totals = [sum(spent.values()) for _, spent in frames]
    mean_total = statistics.fmean(totals)
    stages = {}
    for stage in ran:
        values = [spent[stage.name] for _, spent in frames]
        stages[stage.name] = {
            "phase": stage.phase,
            "covers": stage.covers,
            **_statistics(values),
            "share": statistics.fmean(values) / mean_total,
        }
    total = _statistics(totals)
    return {
        "frames": [
            {
                "sample_token": token,
                "stages_ms": {stage.name: spent[stage.name] / 1e6 for stage in ran},
                **{f"{phase}_ms": phase_ns(spent, phase) / 1e6 for phase in PHASES},
                "total_ms": sum(spent.values()) / 1e6,
            }
            for token, spent in frames
        ],
        "stages": stages,
        "phases": {phase: _statistics([phase_ns(spent, phase) for _, spent in frames]) for phase in PHASES},
        "total": {
            **total,
            "ratio_to_target": total["median_ms"] / TARGET_MS,
            "fastest_ratio_to_target": total["min_ms"] / TARGET_MS,
        },
        "gbg_index_share": stages["gbg_index"]["share"] if "gbg_index" in stages else 0.0,
    }


def run(config: SessionConfig, threads: int = 1, progress: bool = True) -> dict[str, Any]:
    """:func:`measure` in a fresh process, so that torch and the crate's rayon pool get ``threads``."""
    with ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn")) as pool:
        return pool.submit(measure, config, threads, progress).result()


def format_table(results: dict[str, Any]) -> str:
    """The human-readable breakdown of one run: each stage by phase, the total and the target."""
    w, total, load = results["workload"], results["total"], results["machine"]["load_average_1min"]
    wire = w["quant"] + (f" + zstd {w['zstd_level']}" if w["zstd_level"] else "")

    def row(label: str, figures: dict[str, float], share: float | None = None) -> str:
        shown = "" if share is None else f"{100 * share:6.1f}%"
        return f"{label:<63} {figures['median_ms']:>10.2f} {figures['min_ms']:>9.2f} {shown:>7}".rstrip()

    lines = [
        f"one agent's frame: UAV {w['uav']} with {w['peers']} peers on {results['threads']['torch']} "
        f"thread(s), {len(results['frames'])} new keyframes of {w['scene']} after {w['warmup_frames']} "
        "warm-up",
        f"{w['checkpoint']} (config {w['config']}, tasks {'+'.join(w['tasks'])}), images "
        f"{w['image'][0]}×{w['image'][1]}, BEV {w['channels']}×{w['bev'][0]}×{w['bev'][1]}, wire {wire}",
        f"{'stage':<16} {'covers':<46} {'median ms':>10} {'min ms':>9} {'share':>7}",
        "-" * 92,
    ]
    for phase in PHASES:
        lines.append(phase)
        for name, stage in results["stages"].items():
            if stage["phase"] == phase:
                lines.append(row(f"  {name:<14} {stage['covers']}", stage, stage["share"]))
        figures = results["phases"][phase]
        lines.append(row(f"  {phase} total", figures, figures["mean_ms"] / total["mean_ms"]))
    verdict = "met" if total["ratio_to_target"] <= 1 else "MISSED"
    lines += [
        "-" * 92,
        row("frame (sense + perceive)", total),
        f"target {results['target_ms']:g} ms a frame (a keyframe every {results['keyframe_period_ms']:g} "
        f"ms): {total['ratio_to_target']:.2f}× ({verdict}); fastest frame "
        f"{total['fastest_ratio_to_target']:.2f}×",
        f"GBG index build: {100 * results['gbg_index_share']:.1f}% of a frame (built for every keyframe: "
        "each has a new pose)",
        f"share: of the mean frame; the stages add up to the frame. 1-min load {load[0]:.2f} → {load[1]:.2f}",
    ]
    return "\n".join(lines)
