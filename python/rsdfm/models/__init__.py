"""The RS-DFM network, one module per stage (encoder, gbg, hlfdc, message, exchange, fusion, heads,
postprocess).

The network's names are loaded on first use, so that the torch-free modules (the post-processor,
:mod:`rsdfm.models.postprocess`) import without torch.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from rsdfm.models.rsdfm import MODES, RSDFM, build_model

_EXPORTS = {"MODES": "rsdfm.models.rsdfm", "RSDFM": "rsdfm.models.rsdfm", "build_model": "rsdfm.models.rsdfm"}
__all__ = ["MODES", "RSDFM", "build_model"]


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        return getattr(importlib.import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
