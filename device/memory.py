"""Memory the process no longer uses, handed back to the system (after an in-process pipeline rebuild).

A rebuilt pipeline frees the old one's interpreters by reference counting at once (the pipeline holds no
reference cycles; a collection also frees any that a stage might add), but glibc's allocator keeps the freed
pages of the large, short-lived interpreter allocations in its heaps: without a trim the resident size grows by
about one model set per rebuild until fragmentation settles (about 30 % over 50 rebuilds). `malloc_trim(0)`
returns them. Where the C library has no `malloc_trim` (not glibc) only the collection runs.
"""
import ctypes
import ctypes.util
import gc
import os
from typing import Callable, Dict, Optional


def _malloc_trim() -> Optional[Callable[[int], int]]:
    name = ctypes.util.find_library("c")
    try:
        return ctypes.CDLL(name).malloc_trim if name else None
    except (OSError, AttributeError):
        return None


_TRIM = _malloc_trim()


def release_freed_memory() -> bool:
    """Collect unreachable objects, then return the allocator's free pages to the system; True when trimmed."""
    gc.collect()
    if _TRIM is None:
        return False
    _TRIM(0)
    return True


def process_figures() -> Dict[str, float]:
    """This process's resident memory (MB, from /proc/self/status) and its threads (native ones included,
    from /proc/self/task: interpreter thread pools are not Python threads); NaN where /proc is not there."""
    figures = {"rss_mb": float("nan"), "threads": float("nan")}
    try:
        with open("/proc/self/status") as handle:
            for line in handle:
                if line.startswith("VmRSS:"):
                    figures["rss_mb"] = int(line.split()[1]) / 1024.0
        figures["threads"] = float(len(os.listdir("/proc/self/task")))
    except OSError:
        pass
    return figures
