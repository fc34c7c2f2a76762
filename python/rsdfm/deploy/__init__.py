"""What a UAV runs, without the training framework: the network as two ONNX graphs and their runtime.

A UAV runs two graphs per keyframe, split where the crate stands between them (:mod:`rsdfm.deploy.graphs`):

- **sense**: ``image`` → encoder → GBG lift → BEV encoder → HLFDC → its own ``bev`` and the maps it sends
  (``high``, ``low``), which the crate encodes;
- **perceive**: its ``bev``, the peers' maps (decoded and warped into its ground frame by the crate), and
  its fused BEVs of the past keyframes (warped into the present frame by the crate) → fusion → heads.

Whatever depends on the poses is computed outside the graphs, by the same code the torch model runs:
GBG's pooling index (:mod:`rsdfm.models.frustum`, numpy) and every SE(2) warp (the crate). A perceive
graph has one slot per peer of a swarm of fixed size, each with an ``arrived`` flag: a peer whose message
did not arrive is fused with weight exactly 0, the same fusion as without it (fixed shapes, as TensorRT
and most accelerators' compilers want, and one graph for every pattern of arrivals).

``rsdfm export --onnx DIR`` (:mod:`rsdfm.deploy.export`, torch) writes ``sense.onnx``, ``perceive.onnx``
and ``model.json`` (:mod:`rsdfm.deploy.manifest`: the opset, every input's and output's name, dtype and
shape, and what the geometry outside the graphs needs); :mod:`rsdfm.deploy.onnx_model` runs them with
onnxruntime and imports neither torch nor timm; :mod:`rsdfm.deploy.live` serves a running session's
topics to Foxglove. All need the ``deploy`` extra (:func:`require_extra`).
"""

from __future__ import annotations

import importlib
from types import ModuleType

from rsdfm.errors import UsageError

#: What ``pip`` installs for the ``deploy`` extra (pinned in requirements/deploy.txt).
EXTRA_INSTALL = "pip install 'rsdfm[deploy]' (onnx, onnxscript, onnxruntime, foxglove-sdk)"


def require_extra(module: str, what: str) -> ModuleType:
    """Import ``module`` of the ``deploy`` extra for ``what`` (e.g. ``"rsdfm export --onnx"``).

    Raises:
        UsageError: it is not installed; the one line says what to install.
    """
    try:
        return importlib.import_module(module)
    except ImportError:
        raise UsageError(
            f"{what} needs the deploy extra ({module} is not installed): {EXTRA_INSTALL}"
        ) from None
