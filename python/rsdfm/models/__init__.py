"""The RS-DFM network, one module per stage (encoder, gbg, hlfdc, exchange, fusion, heads)."""

from rsdfm.models.rsdfm import MODES, RSDFM, build_model

__all__ = ["MODES", "RSDFM", "build_model"]
