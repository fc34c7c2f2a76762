"""`rsdfm bench step`: the training step of a run config under each arithmetic, side by side.

Each variant (a ``train.precision``) gets its own copy of the same initial model and optimiser; the
rounds alternate the variants over the same batches (forward with every task and collaboration, backward,
clip, AdamW step: what ``rsdfm train`` does per step), so that a machine whose load drifts slows them alike.
The first round warms up and is not counted. Reported: median seconds per step, steps per hour, and each
variant's speed over the first one's.
"""

from __future__ import annotations

import copy
import statistics
import time
from pathlib import Path
from typing import Any

import torch

from rsdfm.config import RunConfig


def run(
    config: RunConfig,
    data: Path,
    precisions: tuple[str, ...],
    steps: int,
    rounds: int,
    threads: int,
) -> dict[str, Any]:
    """Time ``steps`` training steps per variant in each of ``rounds`` rounds (plus one warm-up)."""
    from rsdfm.data import collate, make_dataset
    from rsdfm.models import build_model
    from rsdfm.runtime import set_threads
    from rsdfm.train.trainer import training_loss

    set_threads(threads)
    dataset = make_dataset(config, data, "train")
    # Samples with every past keyframe, as nearly all the trainer's are: a scene's first frames have
    # none to fuse, and their step would be the cheaper one (V2X-ViT's half).
    whole = [i for i, (_, frame) in enumerate(dataset.index) if frame >= config.data.past_frames]
    samples = whole or list(range(len(dataset)))
    stride = max(1, len(samples) // steps)
    batches = [collate([dataset[samples[(k * stride) % len(samples)]]]) for k in range(steps)]
    torch.manual_seed(config.seed)
    initial = build_model(config).train()
    variants = {}
    for precision in precisions:
        model = copy.deepcopy(initial)
        optimizer = torch.optim.AdamW(model.parameters(), lr=config.train.lr)
        variants[precision] = (
            model,
            optimizer,
            config.replace(train=config.train.replace(precision=precision)),
        )
    seconds: dict[str, list[float]] = {precision: [] for precision in precisions}
    for round_index in range(rounds + 1):
        for precision, (model, optimizer, variant) in variants.items():
            for batch in batches:
                started = time.perf_counter()
                losses = training_loss(model, model, batch, variant)
                optimizer.zero_grad(set_to_none=True)
                losses["total"].backward()
                torch.nn.utils.clip_grad_norm_(model.parameters(), variant.train.grad_clip)
                optimizer.step()
                if round_index > 0:
                    seconds[precision].append(time.perf_counter() - started)
    medians = {precision: statistics.median(values) for precision, values in seconds.items()}
    baseline = medians[precisions[0]]
    return {
        "config": config.name,
        "data": str(data),
        "threads": threads,
        "steps_per_round": steps,
        "rounds": rounds,
        "seconds_per_step": medians,
        "steps_per_hour": {precision: 3600 / median for precision, median in medians.items()},
        "speedup": {precision: baseline / median for precision, median in medians.items()},
        "times_s": seconds,
    }


def format_table(results: dict[str, Any]) -> str:
    """The results as a table, one row per variant."""
    first = next(iter(results["seconds_per_step"]))
    lines = [
        f"training step of `{results['config']}` on {results['threads']} thread(s), "
        f"median of {results['rounds']} × {results['steps_per_round']} steps",
        f"{'precision':<10} {'s/step':>8} {'steps/h':>9} {'vs ' + first:>9}",
    ]
    for precision, median in results["seconds_per_step"].items():
        lines.append(
            f"{precision:<10} {median:>8.3f} {results['steps_per_hour'][precision]:>9.0f} "
            f"{results['speedup'][precision]:>8.2f}×"
        )
    return "\n".join(lines)
