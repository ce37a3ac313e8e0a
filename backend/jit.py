"""Compiled kernels for the backend's hot loops: numba's ``njit``, cached on disk.

Why compiled loops: the backend's arrays are tiny (a few cameras x 17 joints), so numpy's fixed cost per call
(~1-5 us, dozens of calls per stage) and its temporaries dominate every stage; the same arithmetic written as
plain loops and compiled by numba (a well-kept LLVM compiler for numpy code) runs in a few microseconds per
call. The machine code is cached next to the sources, or in NUMBA_CACHE_DIR (the systemd unit sets it),
so only the first run on a machine compiles; where no cache is writable it compiles in memory at each start.
"""
from typing import Callable, TypeVar

import numba

F = TypeVar("F", bound=Callable)


def kernel(function: F) -> F:
    """`function` compiled in nopython mode (no Python objects inside, the GIL released), cached when possible.

    fastmath stays off: the results must match the numpy reference implementations and the IEEE handling of
    NaN and inf that the callers rely on."""
    try:
        return numba.njit(cache=True, nogil=True)(function)
    except RuntimeError:    # numba finds no writable cache location for this file: compile without caching
        return numba.njit(nogil=True)(function)
