"""`rsdfm dataset-stats`: the paper's dataset charts for a nuScenes-layout dataset; `rsdfm import-splits`:
a ``splits.json`` beside a dataset's tables from DHD's ``splits.py`` (or any split file)."""

from __future__ import annotations

import argparse
from pathlib import Path

from rsdfm.commandline import add_out_dir, add_quiet, say, write_json


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "dataset-stats",
        help="dataset charts: occlusion, objects per class, distances, objects per observation",
        description="Compute the four dataset charts of the paper (PNG) and their numbers (JSON) for a "
        "nuScenes-layout dataset such as `rsdfm simulate` writes.",
    )
    parser.add_argument(
        "root", type=Path, help="dataset folder (holds v1.0-*/) or a folder holding it (Air-Co-Pred's root)"
    )
    add_out_dir(parser, "directory for the PNGs and dataset_stats.json")
    parser.add_argument(
        "--table-version",
        default=None,
        metavar="NAME",
        help="table directory name (default: the only v1.0-*)",
    )
    add_quiet(parser)
    parser.set_defaults(handler=run_dataset_stats)

    splits = subparsers.add_parser(
        "import-splits",
        help="write a dataset's splits.json from DHD's splits.py (read as data, never run)",
        description="Read the scene lists of a split file (DHD's splits.py, which Air-Co-Pred's users copy "
        "over the nuScenes devkit's, or a splits.json) and write them as splits.json beside the dataset's "
        "tables, where `rsdfm train|eval|demo|swarm --data DATA` find it. Every scene named must be in the "
        "dataset.",
    )
    splits.add_argument("split_file", type=Path, metavar="SPLITS", help="splits.py or splits.json")
    splits.add_argument(
        "--data",
        required=True,
        type=Path,
        help="the dataset (its root, its trainval/, or its table folder's)",
    )
    splits.add_argument(
        "--table-version",
        default=None,
        metavar="NAME",
        help="table directory name (default: the only v1.0-*)",
    )
    add_quiet(splits)
    splits.set_defaults(handler=run_import_splits)


def run_dataset_stats(args: argparse.Namespace) -> int:
    from rsdfm.data.stats import write_statistics

    stats = write_statistics(args.root, args.out, args.table_version)
    per_class = stats["objects_per_class"]["annotations"]
    occ = stats["occlusion_within_single_view"]
    total = max(sum(occ["counts"]), 1)
    say(
        args,
        f"{stats['tables']}: {stats['scenes']} scenes, {stats['samples']} samples, {stats['images']} images",
    )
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


def run_import_splits(args: argparse.Namespace) -> int:
    from rsdfm.data.splits import SPLITS_JSON, read_split_file
    from rsdfm.data.tables import NuScenesTables
    from rsdfm.errors import InputError

    splits = read_split_file(args.split_file)
    tables = NuScenesTables(args.data, args.table_version)
    scenes = {scene["name"] for scene in tables.tables["scene"]}
    for split, names in splits.items():
        unknown = [name for name in names if name not in scenes]
        if unknown:
            raise InputError(
                f"{args.split_file}: split '{split}' names scene {unknown[0]}, which {tables.table_dir} lacks"
            )
    target = tables.root / SPLITS_JSON
    write_json(target, splits, indent=1)
    say(args, f"wrote {target}: " + ", ".join(f"{name} {len(names)}" for name, names in splits.items()))
    return 0
