"""Where a run computes: ``train.device`` resolved to a torch device, and the process-group backend of it.

``auto`` is CUDA when torch sees a GPU, else the CPU. Under torchrun each rank takes its own GPU: ``auto``
and ``cuda`` resolve to ``cuda:LOCAL_RANK`` (one process per GPU, as DDP expects), ``cuda:N`` stays as
named. The CPU path is the one the project is tested on, and it is unchanged by this: the model, the
batches and the targets stay where they are.
"""

from __future__ import annotations

import os

import torch

from rsdfm.config import RunConfig
from rsdfm.config_base import validate
from rsdfm.errors import UsageError


def with_device(config: RunConfig, device: str | None) -> RunConfig:
    """``config`` computing on ``device`` (a ``--device``; None: as it was), an unknown one a one-line
    :class:`~rsdfm.errors.UsageError` naming ``train.device``."""
    if device is None:
        return config
    return config.replace(
        train=validate(type(config.train), {**dict(config.train), "device": device}, "train")
    )


def resolve_device(config: RunConfig) -> torch.device:
    """The torch device of ``config.train.device`` on this machine and torchrun rank.

    Raises :class:`~rsdfm.errors.UsageError` (one line naming ``train.device``) when CUDA is asked for and
    torch sees none, or the index names a GPU that is not there.
    """
    requested = config.train.device
    if requested == "cpu" or (requested == "auto" and not torch.cuda.is_available()):
        return torch.device("cpu")
    if not torch.cuda.is_available():
        raise UsageError(
            f"train.device is {requested!r} but torch sees no CUDA device "
            f"(torch {torch.__version__}, built with CUDA {torch.version.cuda}); use cpu or auto"
        )
    index = int(requested.partition(":")[2] or os.environ.get("LOCAL_RANK", "0"))
    if index >= torch.cuda.device_count():
        raise UsageError(
            f"train.device names cuda:{index} but torch sees {torch.cuda.device_count()} CUDA device(s)"
        )
    return torch.device("cuda", index)


def process_group_backend(device: torch.device) -> str:
    """The torchrun process group's backend for ranks computing on ``device``: NCCL on GPUs, gloo on
    the CPU."""
    return "nccl" if device.type == "cuda" else "gloo"
