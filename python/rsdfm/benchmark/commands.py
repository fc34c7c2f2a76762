"""`rsdfm benchmark` (heavy imports happen inside the handler)."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from rsdfm.commandline import (
    add_json,
    add_out_dir,
    add_quiet,
    add_threads,
    say,
    warn,
    write_json,
    write_output,
)
from rsdfm.errors import InputError, UsageError


def register(subparsers: argparse._SubParsersAction) -> None:
    benchmark = subparsers.add_parser(
        "benchmark",
        help="train and evaluate every method of a suite: the paper's Tables I-VI and a bandwidth figure",
        description="Run a benchmark suite into DIR: cells/ (one training run per cell, resumed and skipped "
        "by a hash of its config and dataset), benchmark.json, benchmark.md, bandwidth.png and the "
        "learning curves learning-<task>.png. Run it "
        "again to go on where it stopped; --only runs some methods or sections and keeps the other results.",
    )
    benchmark.add_argument(
        "--suite",
        required=True,
        metavar="NAME|PATH",
        help="smoke (minutes, on the shipped tiny data), cpu, paper, or a suite YAML",
    )
    benchmark.add_argument("--data", type=Path, help="dataset root (default: the suite's)")
    add_out_dir(benchmark, "benchmark directory", default=Path("runs/benchmark"))
    benchmark.add_argument(
        "--only",
        nargs="+",
        metavar="NAME",
        help="methods (rsdfm, v2vnet, ...) or sections (ablation, window, wire, sweep)",
    )
    benchmark.add_argument(
        "--seeds",
        nargs="+",
        type=int,
        metavar="SEED",
        help="add these seeds to the suite's, for every row and section (a suite declares its own, at "
        "least 3, the same for every row)",
    )
    benchmark.add_argument(
        "--collect",
        action="store_true",
        help="train and evaluate nothing: gather the cells already evaluated (each result the mean over "
        "the seeds there) and list the cells not finished",
    )
    add_threads(
        benchmark,
        "torch CPU threads of each cell's training (default: the suite's train.num_threads; not part of a "
        "cell, so a cell resumes under another count)",
    )
    add_json(benchmark, "also write benchmark.json here")
    add_quiet(benchmark)
    benchmark.set_defaults(handler=run_benchmark)


def run_benchmark(args: argparse.Namespace) -> int:
    from rsdfm.benchmark.report import bandwidth_figure, learning_curves, markdown
    from rsdfm.benchmark.runner import merge, read_previous, run_suite
    from rsdfm.benchmark.statistics import add_statistics
    from rsdfm.benchmark.suite import load_suite
    from rsdfm.files import exclusive, resolve_path

    suite = load_suite(args.suite, args.seeds or ())
    if args.data is not None:
        data = args.data
    elif suite.data is not None:
        data = resolve_path(suite.data)
    else:
        raise UsageError(f"suite {suite.name} names no dataset: pass --data")
    if not (data / "splits.json").is_file():
        raise InputError(f"{data} is not an rsdfm dataset (no splits.json; see `rsdfm simulate`)")
    out = args.out
    check_suite(read_previous(out / "benchmark.json"), suite.name, out)
    fresh = run_suite(suite, data, out, args.only, not args.quiet, collect=args.collect, threads=args.threads)
    # Parts of one suite may run side by side: the read, merge and write of the document are one step.
    with exclusive(out / ".benchmark.lock"):
        previous = read_previous(out / "benchmark.json")
        check_suite(previous, suite.name, out)
        document = add_statistics(merge(previous, fresh.document), out)
        write_json(out / "benchmark.json", document)
        write_output(out / "benchmark.md", markdown(document).encode())
        bandwidth_figure(document, out / "bandwidth.png")
        learning_curves(document, out)
    if fresh.failure is not None:
        raise fresh.failure
    for cell in fresh.missing:
        warn(args, f"not finished, left out: {cell}")
    say(args, markdown(document))
    if args.json is not None:
        write_json(args.json, document)
    return 0


def check_suite(previous: dict[str, Any] | None, suite: str, out: Path) -> None:
    """Refuse a benchmark directory that holds another suite's document."""
    if previous is not None and previous.get("suite") != suite:
        raise UsageError(f"{out} holds suite {previous.get('suite')!r}, not {suite!r}: choose another --out")
