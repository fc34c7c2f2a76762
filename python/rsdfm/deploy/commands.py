"""`rsdfm export`: what inference needs of a checkpoint, as a small torch checkpoint or as the ONNX graphs
a UAV runs (heavy imports happen inside the handler)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from rsdfm.commandline import add_quiet, positive_int, say

#: The swarm a perceive graph has peer slots for unless ``--uavs`` says otherwise (the demo's five).
DEFAULT_UAVS = 5


def register(subparsers: argparse._SubParsersAction) -> None:
    export = subparsers.add_parser(
        "export",
        help="export a checkpoint for inference: a small torch checkpoint, or ONNX graphs for a UAV",
        description="Strip a training checkpoint to what inference needs (-o FILE; weights optionally "
        "fp16), or write the two graphs a UAV runs per keyframe, sense and perceive, as ONNX with their "
        "model.json (--onnx DIR; needs the deploy extra: pip install 'rsdfm[deploy]').",
    )
    export.add_argument("checkpoint", type=Path, help="a checkpoint from `rsdfm train` or `rsdfm export`")
    target = export.add_mutually_exclusive_group(required=True)
    target.add_argument("-o", "--output", type=Path, metavar="FILE", help="the exported torch checkpoint")
    target.add_argument(
        "--onnx",
        type=Path,
        metavar="DIR",
        help="write sense.onnx, perceive.onnx and model.json into DIR",
    )
    export.add_argument(
        "--half", action="store_true", help="store float weights as fp16 (loaded back as fp32; with -o)"
    )
    export.add_argument("--data-command", help="the command that generated the training data, for the record")
    export.add_argument(
        "--uavs",
        type=positive_int,
        metavar="N",
        help=f"with --onnx: the swarm size, N - 1 peer slots in the perceive graph (default {DEFAULT_UAVS})",
    )
    add_quiet(export)
    export.set_defaults(handler=run_export)


def run_export(args: argparse.Namespace) -> int:
    from rsdfm.errors import UsageError

    if args.onnx is None:
        if args.uavs is not None:
            raise UsageError("--uavs sizes the ONNX perceive graph: it goes with --onnx")
        from rsdfm.models.checkpoint import export_checkpoint

        export_checkpoint(args.checkpoint, args.output, half=args.half, data_command=args.data_command)
        print(f"wrote {args.output} ({args.output.stat().st_size / 1e6:.1f} MB)", file=sys.stderr)
        return 0
    if args.half or args.data_command:
        raise UsageError("--half and --data-command go with -o FILE (a torch checkpoint), not --onnx")
    uavs = DEFAULT_UAVS if args.uavs is None else args.uavs
    if uavs < 2:
        raise UsageError(f"--uavs {uavs}: a perceive graph fuses peers, so a swarm of at least 2")
    from rsdfm.deploy.export import export_onnx

    manifest = export_onnx(args.checkpoint, args.onnx, uavs)
    sizes = ", ".join(
        f"{spec.file} ({(args.onnx / spec.file).stat().st_size / 1e6:.1f} MB)"
        for spec in (manifest.graphs.sense, manifest.graphs.perceive)
    )
    say(args, f"wrote {sizes} and model.json into {args.onnx} (opset {manifest.opset}, {uavs} UAVs)")
    worst = ", ".join(f"{name} {value:.1e}" for name, value in manifest.verified.items())
    say(args, f"onnxruntime vs torch on the example, largest relative difference: {worst}")
    return 0
