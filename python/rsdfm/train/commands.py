"""`rsdfm train` and `rsdfm eval` (heavy imports happen inside the handlers)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def register(subparsers: argparse._SubParsersAction) -> None:
    train = subparsers.add_parser(
        "train",
        help="train RS-DFM on a dataset (also under torchrun, DDP on gloo)",
        description="Train RS-DFM into RUN_DIR: config.yaml, log.csv, checkpoints/{last,best}.pt.",
    )
    train.add_argument(
        "--config", required=True, help="a config name in rsdfm/configs (paper, cpu, ...) or a YAML path"
    )
    train.add_argument(
        "--data", required=True, type=Path, help="dataset root (nuScenes layout, from `rsdfm simulate`)"
    )
    train.add_argument("--out", required=True, type=Path, help="run directory")
    train.add_argument(
        "--resume", action="store_true", help="continue the run in --out from its last checkpoint"
    )
    train.set_defaults(handler=run_train)

    evaluate = subparsers.add_parser(
        "eval",
        help="evaluate a checkpoint: no-collaboration vs RS-DFM, long and short range",
        description="Evaluate a checkpoint with nuScenes-style detection metrics; prints a table.",
    )
    evaluate.add_argument("--checkpoint", required=True, type=Path)
    evaluate.add_argument("--data", required=True, type=Path, help="dataset root")
    evaluate.add_argument("--split", default="val", help="dataset split (default val)")
    evaluate.add_argument("--json", type=Path, help="write the metrics as JSON here ('-' for stdout)")
    evaluate.add_argument("--max-samples", type=int, help="evaluate only the first N samples")
    evaluate.add_argument("--no-timing", action="store_true", help="skip the inference-time benchmark")
    evaluate.add_argument(
        "--threads", type=int, help="torch CPU threads (default: the config's train.num_threads)"
    )
    evaluate.set_defaults(handler=run_eval)

    export = subparsers.add_parser(
        "export",
        help="write a small inference checkpoint (weights + config + provenance, no optimizer state)",
        description="Strip a training checkpoint to what inference needs; weights optionally stored as fp16.",
    )
    export.add_argument("checkpoint", type=Path, help="a checkpoint from `rsdfm train`")
    export.add_argument("out", type=Path, help="the exported checkpoint")
    export.add_argument(
        "--half", action="store_true", help="store float weights as fp16 (loaded back as fp32)"
    )
    export.add_argument("--data-command", help="the command that generated the training data, for the record")
    export.set_defaults(handler=run_export)


def run_train(args: argparse.Namespace) -> int:
    from rsdfm.config import load_config
    from rsdfm.train.trainer import train

    config = load_config(args.config)
    last = train(config, args.data, args.out, resume=args.resume)
    print(f"last checkpoint: {last}", file=sys.stderr)
    return 0


def run_eval(args: argparse.Namespace) -> int:
    import torch

    from rsdfm.data import make_dataset
    from rsdfm.errors import UsageError
    from rsdfm.models.checkpoint import model_from_checkpoint
    from rsdfm.runtime import set_threads
    from rsdfm.train.evaluation import evaluate, format_table, time_inference
    from rsdfm.train.trainer import make_loader

    if args.max_samples is not None and args.max_samples < 1:
        raise UsageError("--max-samples must be at least 1")
    if args.threads is not None and args.threads < 1:
        raise UsageError("--threads must be at least 1")
    model, config, checkpoint = model_from_checkpoint(args.checkpoint)
    threads = config.train.num_threads if args.threads is None else args.threads
    config = config.replace(train=config.train.replace(num_threads=threads, batch_size=1))
    set_threads(threads)
    dataset = make_dataset(config, args.data, args.split)
    if len(dataset) == 0:
        raise UsageError(f"split {args.split!r} of {args.data} has no samples")
    loader = make_loader(dataset, config)
    result = evaluate(model, loader, config, max_batches=args.max_samples)
    result["checkpoint"] = str(args.checkpoint)
    result["data"] = str(args.data)
    result["split"] = args.split
    result["config"] = config.to_dict()
    result["training"] = {
        k: checkpoint[k] for k in ("step", "train_seconds", "provenance") if k in checkpoint
    }
    if not args.no_timing:
        with torch.no_grad():
            result["inference"] = time_inference(model, next(iter(loader)))
    print(format_table(result))
    if "inference" in result:
        timing = result["inference"]
        print(
            f"inference, {timing['uavs']} UAVs per frame on {timing['threads']} threads: "
            f"RS-DFM {timing['rsdfm_seconds_per_frame']:.3f} s, "
            f"no-collab {timing['no_collab_seconds_per_frame']:.3f} s"
        )
    if args.json is not None:
        text = json.dumps(result, indent=2)
        if str(args.json) == "-":
            print(text)
        else:
            args.json.parent.mkdir(parents=True, exist_ok=True)
            args.json.write_text(text + "\n")
    return 0


def run_export(args: argparse.Namespace) -> int:
    from rsdfm.models.checkpoint import export_checkpoint

    export_checkpoint(args.checkpoint, args.out, half=args.half, data_command=args.data_command)
    print(f"wrote {args.out} ({args.out.stat().st_size / 1e6:.1f} MB)", file=sys.stderr)
    return 0
