"""Unsigned fields of any bit widths at any bit offsets of a big-endian bitstream, read and written in one pass
of array operations over all of them (the fields of many rows, of several layouts and messages).

Hand-written because no well-kept Python library packs arbitrary bit widths from numpy arrays; the stdlib
`struct` and numpy dtypes stop at whole bytes. Works on numpy 1.16 (no `bitorder=` argument needed).
"""

import numpy as np


def write_fields(codes: np.ndarray, ends: np.ndarray, words: int) -> bytes:
    """The big-endian bitstream of `words` 32-bit words holding each of `codes` (non-negative integers, any
    shape) in the bits just before its bit offset `ends` (int64, same shape), zero elsewhere: every field, of
    any layout, in one pass. Fields must not overlap, each code must fit its field, and no field may be wider
    than 32 bits. Each field adds its part to the (at most two) words it touches; the parts' bits are
    disjoint, so the float64 sums that np.bincount makes are exact."""
    ends = ends.ravel()
    last_word = (ends - 1) >> 5                     # the word that holds a field's last bit
    # The field placed in the 64 bits of (that word - 1, that word): its low half goes to that word, its high
    # half (zero unless the field straddles two words) to the one before.
    shifted = np.asarray(codes).astype(np.int64).ravel() << ((-ends) & 31)
    sums = np.bincount(last_word, shifted & 0xFFFFFFFF, words)
    sums[:-1] += np.bincount(last_word, shifted >> 32, words)[1:]
    return sums.astype(">u4").tobytes()


def read_fields(data: bytes, starts: np.ndarray, widths: np.ndarray) -> np.ndarray:
    """The unsigned fields of `widths` (1..25) bits that begin at bit `starts` (both uint32 arrays of any one
    shape) of the big-endian bitstream `data`, as uint32: one gather of 32-bit windows for all of them, so rows
    of different layouts (and several messages' streams laid end to end) unpack in one pass. Every field must
    lie inside `data`."""
    # The 4 bytes at every byte offset, read as one big-endian word: an overlapping view, made native once.
    windows = np.ndarray((len(data) + 1,), ">u4", data + b"\0\0\0\0", strides=(1,)).astype(np.uint32)
    byte, bit = np.divmod(starts, 8)
    return (windows[byte] << bit) >> (32 - widths)   # uint32: the left shift drops the bits before the field
