"""`rsdfm dataset-stats`: the paper's dataset charts for a nuScenes-layout dataset."""

from __future__ import annotations

import argparse
from pathlib import Path

from rsdfm.commandline import add_out_dir, add_quiet, say


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "dataset-stats",
        help="dataset charts: occlusion, objects per class, distances, objects per observation",
        description="Compute the four dataset charts of the paper (PNG) and their numbers (JSON) for a "
        "nuScenes-layout dataset such as `rsdfm simulate` writes.",
    )
    parser.add_argument("root", type=Path, help="dataset root (holds v1.0-*/)")
    add_out_dir(parser, "directory for the PNGs and dataset_stats.json")
    parser.add_argument(
        "--table-version",
        default=None,
        metavar="NAME",
        help="table directory name (default: the only v1.0-*)",
    )
    add_quiet(parser)
    parser.set_defaults(handler=run_dataset_stats)


def run_dataset_stats(args: argparse.Namespace) -> int:
    from rsdfm.data.stats import write_statistics

    stats = write_statistics(args.root, args.out, args.table_version)
    per_class = stats["objects_per_class"]["annotations"]
    occ = stats["occlusion_within_single_view"]
    total = max(sum(occ["counts"]), 1)
    say(args, f"{stats['scenes']} scenes, {stats['samples']} samples, {stats['images']} images")
    say(args, "annotations per class: " + ", ".join(f"{c} {n}" for c, n in per_class.items()))
    say(
        args,
        "occlusion in a view:   "
        + ", ".join(f"{b} {100 * n / total:.1f}%" for b, n in zip(occ["bins"], occ["counts"], strict=True)),
    )
    dist = stats["object_drone_distance_m"]
    if dist["median"] is not None:
        say(args, f"object–drone distance: median {dist['median']:.1f} m, mean {dist['mean']:.1f} m")
    seen = stats["objects_seen_by_n_uavs"]
    say(
        args,
        "seen by n UAVs:        "
        + ", ".join(f"{n}: {c}" for n, c in zip(seen["n"], seen["counts"], strict=True)),
    )
    say(args, f"wrote {args.out / 'dataset_stats.json'} and {len(stats['figures'])} figures")
    return 0
