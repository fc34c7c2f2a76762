"""The torch backend's own stages in `rsdfm bench session`: forward hooks on an agent's modules.

Imported only by the process that times the torch backend (the onnx one imports neither torch nor timm):
each module of the agent's own copy of the model is timed as its stage (``encoder``, ``gbg``, ``hlfdc``,
``det_head``, ``seg_head``, ``pred_head``) on the bench's clock.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from contextlib import ExitStack, contextmanager

from torch import nn

from rsdfm.session.torch_network import TorchNetwork


@contextmanager
def _hooked(
    module: nn.Module, name: str, enter: Callable[[str], None], leave: Callable[[], None]
) -> Iterator[None]:
    """Every forward of ``module`` timed as stage ``name``."""
    entering = module.register_forward_pre_hook(lambda *_: enter(name))
    leaving = module.register_forward_hook(lambda *_: leave(), always_call=True)
    try:
        yield
    finally:
        entering.remove()
        leaving.remove()


@contextmanager
def hooked_modules(
    network: TorchNetwork, enter: Callable[[str], None], leave: Callable[[], None]
) -> Iterator[set[str]]:
    """Time every forward of ``network``'s modules as their stages (``enter(name)`` … ``leave()``) while
    inside; yields the stages of the modules the model has."""
    model = network.model
    modules: dict[str, nn.Module | None] = {
        "encoder": model.encoder,
        "gbg": model.gbg,
        "hlfdc": getattr(model.collaboration, "hlfdc", None),
        "det_head": model.head,
        "seg_head": model.instance_head,
        "pred_head": model.prediction_head,
    }
    with ExitStack() as stack:
        for stage, module in modules.items():
            if module is not None:
                stack.enter_context(_hooked(module, stage, enter, leave))
        yield {stage for stage, module in modules.items() if module is not None}
