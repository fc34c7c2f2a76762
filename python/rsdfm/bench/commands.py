"""`rsdfm bench ...`: benchmarks (not tests); each prints a table and can write its results as JSON."""

from __future__ import annotations

import argparse

from rsdfm.commandline import add_json, add_threads, say, threads_or_available, write_json
from rsdfm.errors import UsageError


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


def run_codec_bench(args: argparse.Namespace) -> int:
    from rsdfm.bench import codec

    if args.repeats < 1:
        raise UsageError("--repeats must be at least 1")
    results = codec.run(repeats=args.repeats, threads=threads_or_available(args.threads))
    say(args, codec.format_table(results))
    if args.json is not None:
        write_json(args.json, results)
    return 0
