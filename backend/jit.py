"""Compiled kernels for the backend's hot loops: numba's ``njit``, cached on disk.

Why compiled loops: the backend's arrays are tiny (a few cameras x 17 joints), so numpy's fixed cost per call
(~1-5 us, dozens of calls per stage) and its temporaries dominate every stage; the same arithmetic written as
plain loops and compiled by numba (a well-kept LLVM compiler for numpy code) runs in a few microseconds per
call. Only the first run compiles; the machine code is cached on disk.

The cache lives in ``$NUMBA_CACHE_DIR`` (the systemd unit sets it) or else ``~/.cache/edgepose/numba``, in a
folder named by a hash of the sources of every kernel module: numba checks only the calling function's own
file, so a kernel that inlines one from another module (``camera_kernels``) would otherwise keep stale code
after that module changed. Where no cache is writable the kernels compile in memory at each start.
"""
import hashlib
import os
from pathlib import Path
from typing import Callable, TypeVar

import numba

F = TypeVar("F", bound=Callable)
_MARK = "@kernel"


def _sources_digest() -> str:
    """A short hash of the backend modules that define kernels (those that use the decorator)."""
    digest = hashlib.sha256()
    for path in sorted(Path(__file__).parent.glob("*.py")):
        text = path.read_bytes()
        if _MARK.encode() in text:
            digest.update(path.name.encode() + b"\0" + text)
    return digest.hexdigest()[:16]


def _cache_dir() -> str:
    base = os.environ.get("NUMBA_CACHE_DIR") or os.path.join(
        os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache"), "edgepose", "numba")
    return os.path.join(base, _sources_digest())


numba.config.CACHE_DIR = _cache_dir()


def kernel(function: F) -> F:
    """`function` compiled in nopython mode (no Python objects inside, the GIL released), cached when possible.

    fastmath stays off: the results must match the numpy reference implementations and the IEEE handling of
    NaN and inf that the callers rely on."""
    try:
        return numba.njit(cache=True, nogil=True)(function)
    except RuntimeError:    # numba finds no writable cache location for this file: compile without caching
        return numba.njit(nogil=True)(function)
