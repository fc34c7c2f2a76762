"""`rsdfm bench session`: one UAV's frame as a drone runs it, stage by stage, on each backend side by side.

A drone has one small computer and a keyframe every 500 ms; the target is sense + perceive ≤ 150 ms on
one thread (issue 13). The bench plays the session config's scene (the demo's by default: the shipped
``cpu`` checkpoint on ``fixtures/airco-tiny``, int8 + zstd on the wire) and times the first UAV's agent
on each backend (``session.backend``): ``torch``, the model itself, and ``onnx``, its export
(``session.onnx``) run by onnxruntime. The agent senses its camera (encoder → GBG → HLFDC → crate encode
of its message and of its local BEV) and perceives the messages all its peers sent in the same keyframe
(crate decode → crate warp → fusion → heads → decoded boxes, and instances and their future when the
model has those heads). The peers' messages of every keyframe are computed first, by the torch backend
in this process: both backends perceive the same bytes.

Each backend is timed in a fresh process of its own (``spawn``), which runs the ego's agent alone: its
start to the end of its first frame (the interpreter, the imports, the network, the dataset, the first
frame; :data:`WARMUP_FRAMES` frames are not timed) and its peak resident memory are measured too, and
the frameworks it imported are reported (the onnx one imports neither torch nor timm). Every timed
keyframe is new to the agent, as on a drone, so nothing keyed on a pose can hit (GBG's pooling index
cache).

What runs is the session's own code, ``UavAgent.sense`` and ``UavAgent.perceive``, unchanged: a
:class:`StageClock` gives every moment of them to the innermost stage running. The stages are the steps
the agent names itself (its ``stage``: GBG's index build, the crate's encode, decode and warps, the
post-processor's decodings; the torch network's fusion, the onnx network's two graph runs) and, on
torch, the model's modules (forward hooks, :mod:`rsdfm.bench.torch_stages`); what is in none of them
(headers, conversions, the perception's arrays) is the phase's ``other``. So a frame's stages add up to
its total exactly. This module imports no torch: the processes import what their backend needs.
"""

from __future__ import annotations

import multiprocessing
import os
import platform
import statistics
import sys
import time
from collections import Counter
from collections.abc import Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass
from typing import Any

from rsdfm.data import make_dataset
from rsdfm.data.sample import Keyframe
from rsdfm.errors import InputError, UsageError
from rsdfm.models.message import uav_id, uav_ids
from rsdfm.models.postprocess import untimed
from rsdfm.session.agent import Network, UavAgent, load_network
from rsdfm.session.config import SessionConfig, resolve_path
from rsdfm.session.demo import scene_indices
from rsdfm.session.runner import stamp_ns_of

#: Sense + perceive of one agent on one thread must fit this (a keyframe every 500 ms).
TARGET_MS = 150.0
KEYFRAME_PERIOD_MS = 500.0
WARMUP_FRAMES = 1
BACKENDS = ("torch", "onnx")
#: The frameworks a backend's process reports if it imported them.
FRAMEWORKS = ("onnxruntime", "timm", "torch")


@dataclass(frozen=True)
class Stage:
    """A part of an agent's frame: its phase (``sense`` or ``perceive``), what it covers and the
    backends that run it."""

    name: str
    phase: str
    covers: str
    backends: tuple[str, ...] = BACKENDS


#: Every stage, in the order of a frame. Those of heads a model lacks never run and are left out.
STAGES = (
    Stage("encoder", "sense", "Swin encoder + neck", ("torch",)),
    Stage("gbg", "sense", "GBG: depth net, BEV pooling, BEV encoder", ("torch",)),
    Stage("gbg_index", "sense", "GBG: frustum and pooling index of the pose"),
    Stage("hlfdc", "sense", "HLFDC encoder", ("torch",)),
    Stage("sense_graph", "sense", "onnxruntime: encoder, GBG, HLFDC", ("onnx",)),
    Stage("encode", "sense", "crate encode: message + local BEV"),
    Stage("sense_other", "sense", "headers, array conversions"),
    Stage("decode", "perceive", "crate decode of the peers' messages"),
    Stage("warp", "perceive", "crate warps into the ego frame: peers', own past"),
    Stage("fuse", "perceive", "low-frequency upsampling + fusion", ("torch",)),
    Stage("det_head", "perceive", "detection head", ("torch",)),
    Stage("seg_head", "perceive", "instance segmentation head", ("torch",)),
    Stage("pred_head", "perceive", "prediction head", ("torch",)),
    Stage("perceive_graph", "perceive", "onnxruntime: upsampling, fusion, heads", ("onnx",)),
    Stage("det_decode", "perceive", "boxes from the heat map"),
    Stage("seg_decode", "perceive", "classes, instances from the centres"),
    Stage("pred_decode", "perceive", "future instances along the flow, tracks"),
    Stage("perceive_other", "perceive", "headers, histories, the perception's arrays"),
)
PHASES = ("sense", "perceive")
PHASE_OF = {stage.name: stage.phase for stage in STAGES}
#: The module stages of the torch backend (its hooks), and the steps of the agent its heads decide.
MODULE_STAGES = ("encoder", "gbg", "hlfdc", "det_head", "seg_head", "pred_head")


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


def required_stages(backend: str, tasks: Sequence[str], peers: int, modules: set[str]) -> set[str]:
    """The stages a frame of ``backend``'s agent must enter with a model of ``tasks`` and messages from
    ``peers`` peers (``modules``: the torch model's hooked modules)."""
    named = {stage.name for stage in STAGES if backend in stage.backends and stage.name not in MODULE_STAGES}
    named -= {"sense_other", "perceive_other"}
    named -= {"seg_decode"} if "seg" not in tasks else set()
    named -= {"pred_decode"} if "pred" not in tasks else set()
    named -= {"decode"} if peers == 0 else set()
    named -= {"warp"} if peers == 0 and "pred" not in tasks else set()
    return named | modules


@contextmanager
def instrumented(agent: UavAgent, clock: StageClock, backend: str) -> Iterator[set[str]]:
    """Time ``agent``'s stages on ``clock`` while inside (its named steps, and on torch its own copy of
    the model's modules); yields the hooked modules' stages."""
    agent.stage = clock.stage
    try:
        with ExitStack() as stack:
            modules: set[str] = set()
            if backend == "torch":
                from rsdfm.bench.torch_stages import hooked_modules
                from rsdfm.session.torch_network import TorchNetwork

                assert isinstance(agent.network, TorchNetwork)
                modules = stack.enter_context(hooked_modules(agent.network, clock.enter, clock.exit))
            yield modules
    finally:
        agent.stage = untimed


def time_frame(
    agent: UavAgent,
    clock: StageClock,
    keyframe: Keyframe,
    seq: int,
    peer_messages: Sequence[bytes],
    required: set[str],
) -> Counter[str]:
    """One frame of ``agent`` (camera 0 of ``keyframe``): it senses and perceives ``peer_messages``;
    returns the ns spent in each stage.

    Raises:
        RuntimeError: a stage in ``required`` was never entered (the pipeline no longer calls what is
            timed), so its time would silently count as ``other``.
    """
    with clock.stage("sense_other"):
        agent.sense_sample(keyframe, 0, seq=seq, stamp_ns=stamp_ns_of(keyframe))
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


def peer_messages(
    network: Network[Any], keyframes: Sequence[Keyframe], config: SessionConfig, progress: bool = True
) -> list[list[bytes]]:
    """Per keyframe, what UAVs 2 … N sent (agents of ``network``): what the timed agent perceives."""
    from tqdm import tqdm

    peers = [
        UavAgent(uav, network, quant=config.quant, zstd_level=config.zstd_level)
        for uav in uav_ids(keyframes[0].images.shape[0])[1:]
    ]
    frames = tqdm(keyframes, desc="peers' messages", unit="frame", disable=not progress)
    return [
        [
            peer.sense_sample(keyframe, view, seq=seq, stamp_ns=stamp_ns_of(keyframe))[0]
            for view, peer in enumerate(peers, 1)
        ]
        for seq, keyframe in enumerate(frames)
    ]


def _indices(dataset: Any, config: SessionConfig) -> list[int]:
    """The scene's keyframes the bench plays (one warm-up and at least one timed)."""
    indices = scene_indices(dataset, config)
    if len(indices) < config.frames or len(indices) <= WARMUP_FRAMES:
        scene = dataset.scenes[dataset.index[indices[0]][0]].name
        raise InputError(
            f"scene {scene} of {config.data} has {len(indices)} keyframes; the bench plays "
            f"{max(config.frames, WARMUP_FRAMES + 1)} ({WARMUP_FRAMES} warm-up)"
        )
    return indices


def measure(
    config: SessionConfig, backend: str, threads: int, messages: list[list[bytes]], started_s: float
) -> dict[str, Any]:
    """Time UAV 1's agent of ``backend`` on the session's keyframes, perceiving ``messages`` (per
    keyframe, its peers'), the first :data:`WARMUP_FRAMES` untimed; returns the JSON-ready results.
    ``started_s``: the wall time (``time.time()``) at which the process was started.

    Runs in a fresh process (see :func:`run`): the crate's rayon pool reads ``RAYON_NUM_THREADS`` when
    it starts, on the crate's first parallel call, and the process's imports are the backend's own.
    """
    os.environ["RAYON_NUM_THREADS"] = str(threads)
    session = config.replace(backend=backend)
    network = load_network(session, threads=threads)
    if backend == "torch":
        from rsdfm.runtime import set_threads

        set_threads(threads)
    dataset = make_dataset(network.config, resolve_path(config.data), config.split)
    indices = _indices(dataset, config)
    agent = UavAgent(uav_id(0), network, quant=config.quant, zstd_level=config.zstd_level)
    clock = StageClock()
    frames = []
    first_frame_s = 0.0
    load_before = os.getloadavg()[0]
    with instrumented(agent, clock, backend) as modules:
        tasks = network.config.model.tasks
        for seq, index in enumerate(indices):
            keyframe = dataset.keyframe(index)
            required = required_stages(backend, tasks, len(messages[seq]), modules)
            spent = time_frame(agent, clock, keyframe, seq, messages[seq], required)
            if seq == 0:
                first_frame_s = time.time() - started_s
            if seq >= WARMUP_FRAMES:
                frames.append((keyframe.sample_token, spent))
    load_after = os.getloadavg()[0]
    return {
        **summarise(frames),
        "start_to_first_frame_s": first_frame_s,
        "peak_rss_mb": peak_rss_mb(),
        "frameworks": [name for name in FRAMEWORKS if name in sys.modules],
        "threads": {"network": threads, "rayon": threads},
        "load_average_1min": [load_before, load_after],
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


def run(
    config: SessionConfig, backends: Sequence[str] = BACKENDS, threads: int = 1, progress: bool = True
) -> dict[str, Any]:
    """Every backend of ``backends`` measured (:func:`measure`) in a fresh process of its own, one after
    the other, on the same peers' messages; returns the JSON-ready results, the backends side by side.

    Raises:
        UsageError: ``onnx`` without ``session.onnx`` (the export to run).
    """
    if "onnx" in backends and config.onnx is None:
        raise UsageError(
            "bench session --backend onnx runs an export: --onnx DIR (of `rsdfm export CHECKPOINT --onnx`)"
        )
    network = load_network(config.replace(backend="torch"))  # the peers' (in this process)
    run_config = network.config
    dataset = make_dataset(run_config, resolve_path(config.data), config.split)
    indices = _indices(dataset, config)
    keyframes = [dataset.keyframe(index) for index in indices]
    messages = peer_messages(network, keyframes, config, progress)
    measured = {}
    for backend in backends:
        with ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn")) as pool:
            measured[backend] = pool.submit(measure, config, backend, threads, messages, time.time()).result()
    return {
        "backends": measured,
        "target_ms": TARGET_MS,
        "keyframe_period_ms": KEYFRAME_PERIOD_MS,
        "workload": {
            "checkpoint": config.checkpoint,
            "onnx": config.onnx,
            "config": run_config.name,
            "tasks": list(run_config.model.tasks),
            "data": config.data,
            "split": config.split,
            "scene": dataset.scenes[dataset.index[indices[0]][0]].name,
            "uav": uav_id(0),
            "peers": len(messages[0]),
            "quant": config.quant,
            "zstd_level": config.zstd_level,
            "warmup_frames": WARMUP_FRAMES,
            "image": list(keyframes[0].images.shape[-2:]),
            "bev": [network.grid.height, network.grid.width],
            "channels": run_config.model.channels,
        },
        "machine": {
            "cpu": platform.processor() or platform.machine(),
            "cpus_available": len(os.sched_getaffinity(0)),
        },
        "versions": {"python": platform.python_version(), **_versions(backends)},
    }


def peak_rss_mb() -> float:
    """This process's peak resident memory in MiB: the kernel's high-water mark of its address space
    (``VmHWM``), which starts afresh at ``exec`` (``getrusage``'s ``ru_maxrss`` would keep the spawning
    parent's)."""
    with open("/proc/self/status") as status:
        kib = next(int(line.split()[1]) for line in status if line.startswith("VmHWM:"))
    return kib / 1024


def _versions(backends: Sequence[str]) -> dict[str, str]:
    from importlib.metadata import version

    names = {"torch": ("torch",), "onnx": ("onnxruntime",)}
    return {name: version(name) for backend in backends for name in names[backend]}


def format_table(results: dict[str, Any]) -> str:
    """The human-readable breakdown of one run: each stage by phase, every backend side by side (median
    ms), the frame against the target, the start to the first frame and the peak memory."""
    w, measured = results["workload"], results["backends"]
    wire = w["quant"] + (f" + zstd {w['zstd_level']}" if w["zstd_level"] else "")
    names = list(measured)
    frames = {len(m["frames"]) for m in measured.values()}
    threads = {m["threads"]["network"] for m in measured.values()}

    def row(label: str, values: list[str]) -> str:
        return f"{label:<62}" + "".join(f"{value:>12}" for value in values)

    def ms(figures: dict[str, float] | None) -> str:
        return "" if figures is None else f"{figures['median_ms']:.2f}"

    lines = [
        f"one agent's frame: UAV {w['uav']} with {w['peers']} peers on {min(threads)} thread(s), "
        f"{min(frames)} new keyframes of {w['scene']} after {w['warmup_frames']} warm-up",
        f"{w['checkpoint']} (config {w['config']}, tasks {'+'.join(w['tasks'])}), images "
        f"{w['image'][0]}×{w['image'][1]}, BEV {w['channels']}×{w['bev'][0]}×{w['bev'][1]}, wire {wire}",
        row("median ms", names),
        "-" * (62 + 12 * len(names)),
    ]
    for phase in PHASES:
        lines.append(phase)
        for stage in STAGES:
            found = [m["stages"].get(stage.name) for m in measured.values()]
            if stage.phase == phase and any(found):
                lines.append(row(f"  {stage.name:<15} {stage.covers}", [ms(f) for f in found]))
        lines.append(row(f"  {phase} total", [ms(m["phases"][phase]) for m in measured.values()]))
    lines += [
        "-" * (62 + 12 * len(names)),
        row("frame (sense + perceive)", [ms(m["total"]) for m in measured.values()]),
        row("fastest frame", [f"{m['total']['min_ms']:.2f}" for m in measured.values()]),
        row(
            f"frame / target {results['target_ms']:g} ms",
            [f"{m['total']['ratio_to_target']:.2f}×" for m in measured.values()],
        ),
        row(
            "process start → end of first frame, s",
            [f"{m['start_to_first_frame_s']:.2f}" for m in measured.values()],
        ),
        row("peak RSS, MB", [f"{m['peak_rss_mb']:.0f}" for m in measured.values()]),
        row("frameworks imported", [",".join(m["frameworks"]) for m in measured.values()]),
        "the stages add up to the frame; 1-min load "
        + ", ".join(
            f"{n} {m['load_average_1min'][0]:.2f} → {m['load_average_1min'][1]:.2f}"
            for n, m in measured.items()
        ),
    ]
    return "\n".join(lines)
