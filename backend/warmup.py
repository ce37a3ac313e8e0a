"""Compile the backend's kernels before the service takes traffic.

numba compiles a kernel at its first call; on a machine whose cache is cold (a fresh install, an upgrade)
that is tens of seconds spread over the first frame sets, which the sensors would see as a backend that
drops frames and sends no feedback. A few steps of a throwaway pipeline on a synthetic scene run every
kernel of the usual path first. Kernels compile by argument types, not values, so the scene need not be
the real rig: a ring of as many cameras with two walking persons exercises association, triangulation,
the skeleton model, tracking (tracks published after `min_hits`) and the feedback reprojection.
"""
import glob
import logging
import os
import time
from typing import Callable, Sequence

import numba
import numpy as np
from edgepose.proto.camera import Camera

from .pipeline import Pipeline
from .sync import FrameSet
from .synthetic import frame_set, ring_rig, walking_persons

log = logging.getLogger(__name__)

# The cache index of one kernel that only the fusion step compiles: without it the cache is cold for the pipeline,
# whatever else (a replay's reader process) has compiled into it already.
_ASSOCIATE_INDEX = "association._associate-*.nbi"


def kernels_cached() -> bool:
    """Whether the fusion step's kernels are in the on-disk cache (`backend.jit`): False on a cold cache, where
    the first frame set would compile them for about a minute."""
    return bool(glob.glob(os.path.join(glob.escape(numba.config.CACHE_DIR), "**", _ASSOCIATE_INDEX), recursive=True))


def warm_up(make_pipeline: Callable[[Sequence[Camera]], Pipeline], cameras: int, *, frames: int = 8,
            fps: float = 30.0) -> float:
    """Run `frames` steps of ``make_pipeline(rig)`` (built like the real one, discarded after) on a synthetic
    ring of `cameras` cameras; returns the seconds it took (compiling, on a cold cache)."""
    started = time.monotonic()
    if not kernels_cached():
        log.warning("backend: compiling the fusion kernels (the first run on this machine or after an upgrade: "
                    "about a minute; cached in %s after that)", numba.config.CACHE_DIR)
    rig = ring_rig(max(2, cameras))
    pipeline = make_pipeline(rig)
    truth = walking_persons(2, frames, fps=fps, seed=0)
    rng = np.random.RandomState(0)
    period_ns = int(1e9 / fps)
    for k in range(frames):
        capture = 10 ** 18 + k * period_ns
        frames_by_sensor = frame_set(rig, truth[k], capture, k, rng=rng)
        pipeline.step(FrameSet(capture, frames_by_sensor), now_ns=capture + period_ns)
    seconds = time.monotonic() - started
    log.log(logging.INFO if seconds >= 1.0 else logging.DEBUG,
            "backend: kernels ready in %.1f s (compiled on the first run on this machine, then cached)", seconds)
    return seconds


def warmed(make_pipeline: Callable[[Sequence[Camera]], Pipeline], cameras: Sequence[Camera]) -> Pipeline:
    """`make_pipeline(cameras)`, the kernels compiled first by `warm_up` where the cache is cold (it says so:
    about a minute), so that a replay's progress and its cost per frame do not carry the compilation."""
    if not kernels_cached():
        warm_up(make_pipeline, len(cameras))
    return make_pipeline(cameras)
