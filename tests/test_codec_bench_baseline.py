"""The benchmark's numpy baseline does the crate's work: it produces the very same message bytes."""

from __future__ import annotations

import numpy as np
import pytest

from rsdfm import codec
from rsdfm.bench.codec import bev_features, numpy_encode


@pytest.mark.parametrize("quant", codec.QUANTS)
def test_numpy_baseline_writes_the_crates_bytes(bev_tensors, message_header, quant: str) -> None:
    high = bev_tensors["high"]
    high[0] = 0.0  # all-zero channel
    high[1] = -np.abs(high[1])  # non-positive channel
    high[2, :, :8] = np.round(high[2, :, :8] * 4) / 4  # values on exact quarter steps (rounding ties)
    expected = codec.encode(bev_tensors, **message_header, quant=quant)
    assert numpy_encode(bev_tensors, **message_header, quant=quant) == expected


def test_numpy_baseline_on_bev_like_maps(rng, message_header) -> None:
    # ~200 k values: enough that a change in the codes' rounding arithmetic (f32 vs f64, ties) shows up.
    tensors = {"high": bev_features(rng, 16, 96, 128), "low": bev_features(rng, 16, 24, 32)}
    assert (tensors["high"] == 0).mean() > 0.2
    grid = (-48.0, 48.0, -36.0, 36.0, 0.75)
    header = {**message_header, "grid": grid}
    expected = codec.encode(tensors, **header, quant="int8")
    assert numpy_encode(tensors, **header, quant="int8") == expected
