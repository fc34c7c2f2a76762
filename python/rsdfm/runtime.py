"""Process-wide runtime settings shared by the commands that run a model (train, eval, sessions)."""

from __future__ import annotations


def set_threads(count: int) -> None:
    """Use ``count`` intra-op CPU threads in torch; 0 keeps torch's default (one per core)."""
    if count > 0:
        import torch

        torch.set_num_threads(count)
