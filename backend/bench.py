"""`edgepose bench backend`: the whole backend step on synthetic frame sets, per-stage median milliseconds.

Stage times are the thread's CPU time (time.thread_time), which other processes on a shared machine inflate
far less than wall time; the wall-clock total and the load average are reported next to them.

Stages timed: decode of the Frame2D bytes in one batch (what the receiver does per poll), sync, then
`Pipeline.step`'s own stages (association, triangulation + UT, skeleton model, tracking, prediction +
reprojection, encoding of the feedback and skeletons). The scene (`synthetic`), 1 px noise: persons walking
inside a ring of cameras that all see everything (`site` "ring"), or along a long hall with cameras on both
walls, each seeing a stretch of it (`site` "hall", a large site: the association prunes the camera pairs
that see nothing in common). "auto" is the ring up to 16 cameras and the hall beyond.
"""
import os
import resource
import sys
import time
from typing import Any, Dict

import numpy as np
from edgepose.proto.wire import WireError, decode_frame2d_many, encode_frame2d

from .pipeline import STAGES, Pipeline, single_threaded_blas
from .sync import FrameSync
from .synthetic import frame_set, hall_length_m, hall_persons, hall_rig, ring_rig, walking_persons

SITES = ("auto", "ring", "hall")


def run(cameras: int = 4, persons: int = 1, *, frames: int = 100, warmup: int = 10, fps: float = 30.0,
        seed: int = 0, site: str = "auto") -> Dict[str, Any]:
    """Benchmark figures as a JSON-ready dict: median and 90th-percentile ms per stage and in total."""
    if cameras < 2 or persons < 1 or frames < 1 or site not in SITES:
        raise ValueError(f"cameras={cameras}, persons={persons}, frames={frames}, site={site!r}: need >= 2 "
                         f"cameras, >= 1 person, >= 1 frame and a site of {', '.join(SITES)}")
    site = ("ring" if cameras <= 16 else "hall") if site == "auto" else site
    if site == "ring":
        rig = ring_rig(cameras, radius_m=max(5.0, 1.5 * np.sqrt(persons)))
        truth = walking_persons(persons, warmup + frames, fps=fps, area_m=max(2.0, np.sqrt(persons)), seed=seed)
        options = {}
    else:
        rig, length = hall_rig(cameras), hall_length_m(cameras)
        truth = hall_persons(persons, warmup + frames, length_m=length, fps=fps, seed=seed)
        options = {"volume_m": [0.0, 0.0, -0.3, length, 8.0, 2.5]}   # the hall, floor to 2.5 m
    rng = np.random.RandomState(seed)
    period_ns = int(1e9 / fps)
    payloads = []
    for k in range(warmup + frames):
        capture = 10 ** 18 + k * period_ns
        sets = frame_set(rig, truth[k], capture, k, noise_px=1.0, rng=rng)
        payloads.append((capture, [encode_frame2d(f) for f in sets.values()]))
    single_threaded_blas()
    pipeline = Pipeline(rig, clock=time.thread_time, association_options=options)
    sync = FrameSync([c.name for c in rig])
    samples: Dict[str, list] = {s: [] for s in ("decode", "sync") + STAGES + ("total", "wall_total")}
    persons_out, errors = [], []
    for k, (capture, messages) in enumerate(payloads):
        w0, t0 = time.perf_counter(), time.thread_time()
        decoded = [f for f in decode_frame2d_many(messages) if not isinstance(f, WireError)]   # as the receiver
        t1 = time.thread_time()
        for f in decoded:
            sync.push(f, capture)
        fs = sync.pop(capture)
        t2 = time.thread_time()
        result = pipeline.step(fs, now_ns=capture)
        wall = time.perf_counter() - w0
        if k < warmup:
            continue
        samples["decode"].append((t1 - t0) * 1e3)
        samples["sync"].append((t2 - t1) * 1e3)
        for stage in STAGES:
            samples[stage].append(result.timings_ms[stage])
        samples["total"].append((t2 - t0) * 1e3 + result.timings_ms["total"])
        samples["wall_total"].append(wall * 1e3)
        persons_out.append(len(result.skeletons.ids))
        if len(result.skeletons.ids):
            present = result.skeletons.conf > 0
            error = np.linalg.norm(truth[k][:, None] - result.skeletons.joints[None], axis=-1)   # (truth, out, J)
            mean = (error * present).sum(-1) / np.maximum(present.sum(-1), 1)
            errors.append(mean.min(axis=0).mean())
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    rss_mb = rss / 2 ** 20 if sys.platform == "darwin" else rss / 1024
    return {
        "cameras": cameras, "persons": persons, "frames": frames, "site": site,
        "median_ms": {k: round(float(np.median(v)), 3) for k, v in samples.items()},
        "p90_ms": {k: round(float(np.percentile(v, 90)), 3) for k, v in samples.items()},
        "persons_published_median": float(np.median(persons_out)),
        "mpjpe_mm": round(1000 * float(np.mean(errors)), 1) if errors else None,
        "max_rss_mb": round(rss_mb, 1),
        "load_average_1min": round(os.getloadavg()[0], 2),
    }
