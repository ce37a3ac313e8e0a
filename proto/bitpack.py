"""Fixed-width unsigned fields packed into a big-endian bitstream, vectorised over rows.

Hand-written because no well-kept Python library packs arbitrary bit widths from numpy arrays; the stdlib
`struct` and numpy dtypes stop at whole bytes. Works on numpy 1.16 (no `bitorder=` argument needed).
"""
import functools
from typing import Sequence, Tuple

import numpy as np


@functools.lru_cache(maxsize=64)
def _bit_layout(widths: Tuple[int, ...]):
    """Per bit of a row: which field it belongs to and its shift within that field."""
    widths = np.asarray(widths, dtype=np.int64)
    field_of_bit = np.repeat(np.arange(len(widths)), widths)
    starts = np.concatenate(([0], np.cumsum(widths)[:-1]))
    position = np.arange(int(widths.sum())) - np.repeat(starts, widths)
    shifts = np.repeat(widths, widths) - 1 - position
    return field_of_bit, shifts.astype(np.uint64), starts


def packed_size(rows: int, widths: Sequence[int]) -> int:
    """Bytes that `rows` rows of fields with these bit widths occupy."""
    return (rows * int(sum(widths)) + 7) // 8   # builtin sum: np.sum converts the list first (~40 us)


def pack(codes: np.ndarray, widths: Sequence[int]) -> bytes:
    """Pack `codes` (rows, fields) of non-negative integers, field f taking widths[f] bits."""
    codes = np.asarray(codes, dtype=np.uint64)
    field_of_bit, shifts, _ = _bit_layout(tuple(widths))
    bits = (codes[:, field_of_bit] >> shifts) & np.uint64(1)
    return np.packbits(bits.astype(np.uint8).ravel()).tobytes()


def unpack(data: bytes, rows: int, widths: Sequence[int]) -> np.ndarray:
    """Inverse of `pack`: (rows, fields) uint64. `data` must hold exactly `packed_size(rows, widths)` bytes."""
    field_of_bit, shifts, starts = _bit_layout(tuple(widths))
    if rows == 0:
        return np.zeros((0, len(widths)), dtype=np.uint64)
    bits = np.unpackbits(np.frombuffer(data, dtype=np.uint8))[: rows * len(field_of_bit)]
    weighted = bits.reshape(rows, -1).astype(np.uint64) << shifts
    return np.add.reduceat(weighted, starts, axis=1)
