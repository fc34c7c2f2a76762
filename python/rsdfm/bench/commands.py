"""`rsdfm bench ...`: benchmarks (not tests); each prints a table and can write its results as JSON."""

from __future__ import annotations

import argparse
from pathlib import Path

from rsdfm.commandline import (
    add_config,
    add_device,
    add_json,
    add_quiet,
    add_run_config,
    add_threads,
    positive_int,
    say,
    threads_or_available,
    write_json,
)
from rsdfm.errors import InputError, UsageError


def register(subparsers: argparse._SubParsersAction) -> None:
    bench = subparsers.add_parser(
        "bench", help="benchmarks: ratios against baselines measured in the same run"
    )
    benches = bench.add_subparsers(
        dest="benchmark", metavar="BENCHMARK", required=True, parser_class=type(bench)
    )
    codec = benches.add_parser(
        "codec",
        help="the crate's warp, encode and decode against torch, numpy and memcpy",
        description="Paper-size message (high 32×200×200, low 32×50×50) and a 64×200×200 SE(2) warp, "
        "measured side by side; torch and the crate's rayon pool run on the same number of threads.",
    )
    add_json(codec, "also write the results as JSON")
    codec.add_argument(
        "--repeats",
        type=int,
        default=20,
        metavar="N",
        help="timed rounds, each running every workload once (median)",
    )
    add_threads(codec, "threads for torch and rayon alike (default: the CPUs available)")
    codec.set_defaults(handler=run_codec_bench)

    session = benches.add_parser(
        "session",
        help="one UAV agent's frame, stage by stage, on torch and onnxruntime side by side, against 150 ms",
        description="Play a scene as `rsdfm demo` does and time the first UAV's frame on new keyframes, "
        "each backend in a fresh process of its own: sense (encoder, GBG, HLFDC, encode) and perceive "
        "(decode every peer's message, warp, fuse, heads, decode), by stage, against 150 ms on one thread "
        "(a keyframe every 500 ms); and each process's start to its first frame and its peak memory.",
    )
    add_config(session, "session config: a YAML path or a shipped name (default demo)", default="demo")
    session.add_argument("--checkpoint", type=Path, help="the model every UAV runs (default: the config's)")
    session.add_argument(
        "--onnx", type=Path, metavar="DIR", help="its export (`rsdfm export --onnx`; default: the config's)"
    )
    session.add_argument(
        "--backend",
        action="append",
        choices=("torch", "onnx"),
        help="a backend to time, repeatable (default: torch, and onnx when there is an export)",
    )
    session.add_argument("--data", type=Path, help="dataset root (default: the config's)")
    session.add_argument(
        "--frames",
        type=positive_int,
        metavar="N",
        help="keyframes to time, after one warm-up (default: the config's frames, less the warm-up)",
    )
    add_threads(session, "the network's and rayon's threads (default 1: a drone's one small computer)")
    add_json(session, "also write the results as JSON")
    add_quiet(session)
    session.set_defaults(handler=run_session_bench)

    step = benches.add_parser(
        "step",
        help="the training step of a run config in fp32 and bf16, side by side (CPU or CUDA)",
        description="Alternate rounds of training steps (forward, backward, AdamW) of each "
        "train.precision on the same batches, from the same initial model; medians, the speed of "
        "each over the first, the crate exchange's share of a step and (CUDA) the peak GPU memory.",
    )
    add_run_config(step)
    step.add_argument("--data", type=Path, help="dataset root (default: the shipped tiny one)")
    step.add_argument(
        "--precision",
        nargs="+",
        choices=("fp32", "bf16"),
        default=["fp32", "bf16"],
        help="the variants, the first the baseline (default fp32 bf16)",
    )
    step.add_argument(
        "--steps", type=positive_int, default=4, metavar="N", help="steps per round (default 4)"
    )
    step.add_argument("--rounds", type=positive_int, default=3, metavar="N", help="timed rounds (default 3)")
    add_threads(step, "torch threads (default 1)")
    add_device(step, "where to step (default: the config's train.device; auto: CUDA when available)")
    add_json(step, "also write the results as JSON")
    add_quiet(step)
    step.set_defaults(handler=run_step_bench)


def run_step_bench(args: argparse.Namespace) -> int:
    from rsdfm.baselines import register_baselines
    from rsdfm.bench import step
    from rsdfm.config import load_config
    from rsdfm.files import resolve_path
    from rsdfm.train.device import with_device

    register_baselines()  # before the config, which may name one
    config = load_config(args.config, args.overrides)
    config = with_device(config, args.device)
    data = args.data if args.data is not None else resolve_path("fixtures/airco-tiny")
    if not (data / "splits.json").is_file():
        raise InputError(f"{data} is not an rsdfm dataset (no splits.json; see `rsdfm simulate`)")
    precisions = tuple(dict.fromkeys(args.precision))
    results = step.run(config, data, precisions, args.steps, args.rounds, args.threads or 1)
    say(args, step.format_table(results))
    if args.json is not None:
        write_json(args.json, results)
    return 0


def run_codec_bench(args: argparse.Namespace) -> int:
    from rsdfm.bench import codec

    if args.repeats < 1:
        raise UsageError("--repeats must be at least 1")
    results = codec.run(repeats=args.repeats, threads=threads_or_available(args.threads))
    say(args, codec.format_table(results))
    if args.json is not None:
        write_json(args.json, results)
    return 0


def run_session_bench(args: argparse.Namespace) -> int:
    from rsdfm.bench import session
    from rsdfm.session.config import load_session_config, resolve_path

    config = load_session_config(args.config, args.overrides)
    changes = {"checkpoint": args.checkpoint, "data": args.data, "onnx": args.onnx}
    config = config.replace(**{key: str(value) for key, value in changes.items() if value is not None})
    if args.frames is not None:
        config = config.replace(frames=args.frames + session.WARMUP_FRAMES)
    if not resolve_path(config.checkpoint).is_file():
        raise InputError(f"checkpoint {config.checkpoint} does not exist")
    backends = args.backend or (["torch"] if config.onnx is None else list(session.BACKENDS))
    results = session.run(
        config, list(dict.fromkeys(backends)), threads=args.threads or 1, progress=not args.quiet
    )
    say(args, session.format_table(results))
    if args.json is not None:
        write_json(args.json, results)
    return 0
