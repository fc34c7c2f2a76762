"""The collaboration baselines of the paper's tables on RS-DFM's own encoder, GBG, heads and trainer.

Each module is one method's :class:`~rsdfm.models.collaboration.Collaboration`: what its UAVs send, how
(every message encoded by the crate and charged by its bytes, every round and handshake included), and
how each ego fuses it. :func:`register_baselines` adds them to the models' registry under their
``model.collaboration`` names, so that ``build_model`` and checkpoints rebuild them (``rsdfm train`` and
``rsdfm eval`` call it; the models layer never imports this one).

| name | module | sends, per frame and link |
|---|---|---|
| ``v2vnet`` | :mod:`~rsdfm.baselines.v2vnet` | K full state maps (K rounds) |
| ``v2xvit`` | :mod:`~rsdfm.baselines.v2xvit` | one full map (C / r channels) |
| ``when2com`` | :mod:`~rsdfm.baselines.when2com` | query, key; a request, a full map if the weight passes |
| ``who2com`` | :mod:`~rsdfm.baselines.who2com` | query, key; a request, a full map to one partner only |
| ``where2comm`` | :mod:`~rsdfm.baselines.where2comm` | the cells of its confident detections (a sparse map) |
| ``early`` | :mod:`~rsdfm.baselines.early` | its camera image (JPEG), intrinsics and pose |

Late collaboration (:mod:`~rsdfm.baselines.late`) is not a module of a model: it merges the results of
a model run alone on every UAV (``rsdfm eval --late``), sending each UAV's boxes and foreground maps.
"""

from pathlib import Path
from typing import Any

from rsdfm.baselines.early import EarlyCollaboration
from rsdfm.baselines.v2vnet import V2VNet
from rsdfm.baselines.v2xvit import V2XViT
from rsdfm.baselines.when2com import When2com
from rsdfm.baselines.where2comm import Where2comm
from rsdfm.baselines.who2com import Who2com
from rsdfm.config import RunConfig
from rsdfm.models import RSDFM
from rsdfm.models.checkpoint import model_from_checkpoint
from rsdfm.models.collaboration import register_collaboration

BASELINES = {
    "v2vnet": V2VNet,
    "v2xvit": V2XViT,
    "when2com": When2com,
    "who2com": Who2com,
    "where2comm": Where2comm,
    "early": EarlyCollaboration,
}


def register_baselines() -> None:
    """Make every baseline's ``model.collaboration`` name buildable (again: a no-op)."""
    for name, module in BASELINES.items():
        register_collaboration(name, module)


def model_from_any_checkpoint(path: Path) -> tuple[RSDFM, RunConfig, dict[str, Any]]:
    """:func:`rsdfm.models.checkpoint.model_from_checkpoint` for a checkpoint of any method: RS-DFM's or
    a baseline's (registered first)."""
    register_baselines()
    return model_from_checkpoint(path)


__all__ = [
    "BASELINES",
    "EarlyCollaboration",
    "V2VNet",
    "V2XViT",
    "When2com",
    "Where2comm",
    "Who2com",
    "model_from_any_checkpoint",
    "register_baselines",
]
