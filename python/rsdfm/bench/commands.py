"""`rsdfm bench ...`: benchmarks (not tests); each prints a table and can write its results as JSON."""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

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
    codec.add_argument("--json", metavar="OUT", type=Path, help="also write the results to this JSON file")
    codec.add_argument(
        "--repeats",
        type=int,
        default=20,
        metavar="N",
        help="timed rounds, each running every workload once (median)",
    )
    codec.add_argument(
        "--threads",
        type=int,
        default=len(os.sched_getaffinity(0)),
        metavar="N",
        help="threads for torch and rayon alike (default: the CPUs available)",
    )
    codec.set_defaults(handler=run_codec_bench)


def run_codec_bench(args: argparse.Namespace) -> int:
    from rsdfm.bench import codec

    if args.repeats < 1 or args.threads < 1:
        raise UsageError("--repeats and --threads must be at least 1")
    results = codec.run(repeats=args.repeats, threads=args.threads)
    print(codec.format_table(results))
    if args.json:
        try:
            args.json.write_text(json.dumps(results, indent=2) + "\n")
        except OSError as exc:
            raise InputError(f"cannot write {args.json}: {exc.strerror or exc}") from None
        print(f"wrote {args.json}")
    return 0
