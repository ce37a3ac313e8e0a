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


def read_fields(data: bytes, starts: np.ndarray, widths: np.ndarray) -> np.ndarray:
    """The unsigned fields of `widths` (1..25) bits that begin at bit `starts` (both uint32 arrays of any one
    shape) of the big-endian bitstream `data`, as uint32: one gather of 32-bit windows for all of them, so rows
    of different layouts (and several messages' streams laid end to end) unpack in one pass. Every field must
    lie inside `data`."""
    # The 4 bytes at every byte offset, read as one big-endian word: an overlapping view, made native once.
    windows = np.ndarray((len(data) + 1,), ">u4", data + b"\0\0\0\0", strides=(1,)).astype(np.uint32)
    return (windows[starts >> 3] << (starts & 7)) >> (32 - widths)   # uint32: the left shift drops the bits before
