"""The one table uint8 pixel -> model input value, for the detector's and the pose net's input.

A model input scaled linearly to `pixel_range` = (lo, hi) takes pixel v as the real value
lo + (hi - lo) v / 255; a quantised input then stores it by the TFLite convention
real = scale (q - zero_point), i.e. q = round(real / scale) + zero_point clipped to the dtype's range, with
TFLite's rounding (half away from zero, as its TfLiteRound = std::round). The real value and the division
are in float64, so ties fall where the exact arithmetic puts them. A pixel has only 256 values, so the
conversion of a whole image is one lookup.
"""
import functools
from typing import NamedTuple, Optional, Tuple

import numpy as np


class Quantisation(NamedTuple):
    """A tensor's quantisation: real = scale * (q - zero_point), q of `dtype` (the TFLite convention)."""

    scale: float
    zero_point: int
    dtype: type


def round_half_away(values: np.ndarray) -> np.ndarray:
    """Round to the nearest integer, halves away from zero (C's round, which TFLite's quantiser uses; numpy's
    own round sends halves to the even neighbour)."""
    return np.copysign(np.floor(np.abs(values) + 0.5), values)


@functools.lru_cache(maxsize=16)
def pixel_table(pixel_range: Tuple[float, float], quant: Optional[Quantisation] = None) -> np.ndarray:
    """Table (256,) uint8 pixel -> input value: float32 reals for a float input (`quant` None), else the
    quantised values in `quant.dtype`. Cached: treat the result as read-only."""
    low, high = float(pixel_range[0]), float(pixel_range[1])
    real = low + (high - low) * np.arange(256, dtype=np.float64) / 255.0
    if quant is None:
        table = real.astype(np.float32)
    else:
        info = np.iinfo(quant.dtype)
        q = round_half_away(real / float(quant.scale)) + int(quant.zero_point)
        table = np.clip(q, info.min, info.max).astype(quant.dtype)
    table.setflags(write=False)
    return table
