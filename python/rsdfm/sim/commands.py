"""`rsdfm simulate`: generate a multi-UAV dataset in the nuScenes layout."""

from __future__ import annotations

import argparse
from pathlib import Path

from rsdfm.commandline import add_json, add_quiet, say, write_json
from rsdfm.errors import UsageError


def _image_size(text: str) -> tuple[int, int]:
    try:
        width, height = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WxH such as 1600x900, got {text!r}") from None
    if not (16 <= width <= 8192 and 16 <= height <= 8192):
        raise argparse.ArgumentTypeError(f"image size {text} outside 16..8192 pixels")
    return width, height


def _heights(text: str) -> tuple[float, ...]:
    try:
        heights = tuple(float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected comma-separated heights in metres, got {text!r}"
        ) from None
    if not heights or any(not 10.0 <= h <= 300.0 for h in heights):
        raise argparse.ArgumentTypeError(f"UAV heights must be between 10 and 300 m, got {text!r}")
    return heights


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "simulate",
        help="generate a multi-UAV dataset (nuScenes layout, one camera per UAV)",
        description="Simulate town scenes with traffic seen by a UAV swarm and write nuScenes-layout tables, "
        "images and a train/val split file.",
    )
    parser.add_argument("--out", type=Path, help="output directory (created; required unless --benchmark)")
    parser.add_argument("--scenes", type=int, default=2, help="number of scenes (default 2)")
    parser.add_argument("--frames", type=int, default=10, help="2 Hz keyframes per scene (default 10)")
    parser.add_argument("--seed", type=int, default=0, help="random seed; the output is deterministic for it")
    parser.add_argument(
        "--image-size",
        type=_image_size,
        default=(1600, 900),
        metavar="WxH",
        help="image size (default 1600x900)",
    )
    parser.add_argument(
        "--layout",
        choices=("rsdfm", "aircopred"),
        default="rsdfm",
        help="rsdfm: our layout (5 UAVs, each its own ego pose, µs stamps, splits.json); aircopred: "
        "Air-Co-Pred's (DHD's dataset): OUT/trainval/ with 4 UAVs at 50 m on one rig, LIDAR_TOP, sweeps, "
        "10⁷ ticks per second and DHD's splits.py (default rsdfm)",
    )
    parser.add_argument(
        "--uav-heights",
        type=_heights,
        default=None,
        metavar="H,H,...",
        help="flight height of each UAV in metres (default 30,30,30,50,70; not with --layout aircopred, "
        "whose rig flies 4 UAVs at 50 m)",
    )
    parser.add_argument(
        "--val-fraction",
        type=float,
        default=0.15,
        help="fraction of scenes in val, at least one when positive (default 0.15)",
    )
    parser.add_argument("--write-depth", action="store_true", help="also write depth maps (uint16 cm PNG)")
    parser.add_argument(
        "--jpeg-quality", type=int, default=92, help="JPEG quality of the images (default 92)"
    )
    add_quiet(parser)
    add_json(parser, "write the dataset summary (or the --benchmark timings) as JSON")
    parser.add_argument(
        "--benchmark",
        type=int,
        default=0,
        metavar="N",
        help="write nothing: time N frames of one scene at --image-size and print JSON",
    )
    parser.set_defaults(handler=run_simulate)


def run_simulate(args: argparse.Namespace) -> int:
    from rsdfm.sim.nuscenes_writer import LAYOUTS
    from rsdfm.sim.simulate import SimConfig, benchmark_frames, simulate_dataset
    from rsdfm.sim.uavs import DEFAULT_HEIGHTS

    if args.benchmark < 0:
        raise UsageError("--benchmark must be a positive number of frames")
    if args.out is None and not args.benchmark:
        raise UsageError("--out is required (or --benchmark N to time the renderer)")
    if args.scenes < 1 or args.frames < 1:
        raise UsageError("--scenes and --frames must be at least 1")
    if args.seed < 0:
        raise UsageError("--seed must be a non-negative integer")
    if not 0.0 <= args.val_fraction < 1.0:
        raise UsageError("--val-fraction must be in [0, 1)")
    if not 1 <= args.jpeg_quality <= 100:
        raise UsageError("--jpeg-quality must be in 1..100")
    layout = LAYOUTS[args.layout]
    if layout.shared_rig and args.uav_heights is not None:
        raise UsageError(
            f"--uav-heights does not apply to --layout {layout.name}: its rig flies 4 UAVs at 50 m"
        )
    config = SimConfig(
        scenes=args.scenes,
        frames=args.frames,
        seed=args.seed,
        image_size=args.image_size,
        heights=args.uav_heights or DEFAULT_HEIGHTS,
        val_fraction=args.val_fraction,
        write_depth=args.write_depth,
        jpeg_quality=args.jpeg_quality,
        layout=layout,
    )
    if args.benchmark:
        timings = benchmark_frames(config, args.benchmark)
        width, height = timings["image_size"]
        say(
            args,
            f"{timings['frames_timed']} frames of {timings['uavs']} UAVs at {width}x{height}: "
            f"{timings['frame_wall_s']['median']} s wall, {timings['frame_cpu_s']['median']} s CPU per frame "
            f"(median); scene build {timings['scene_build_s']} s",
        )
        if args.json is not None:
            write_json(args.json, timings, indent=1)
        return 0
    existing = [
        path
        for path in (args.out / layout.data_dir / "v1.0-trainval", args.out / layout.data_dir / "samples")
        if path.exists()
    ]
    if existing:
        raise UsageError(f"{existing[0]} exists: will not overwrite a dataset")
    args.out.mkdir(parents=True, exist_ok=True)
    summary = simulate_dataset(args.out, config, progress=not args.quiet)
    say(args, ", ".join(f"{key} {value}" for key, value in summary.items()))
    if args.json is not None:
        write_json(args.json, summary, indent=1)
    return 0
