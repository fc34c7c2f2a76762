"""The RS-DFM network, one module per stage (encoder, gbg, hlfdc, exchange, fusion, heads)."""

from rsdfm.models.rsdfm import MODES, RSDFM, FrameOutputs, build_model

__all__ = ["MODES", "RSDFM", "FrameOutputs", "build_model"]
