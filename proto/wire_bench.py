"""`edgepose bench wire`: message sizes, precision and codec speed on a realistic sensor frame.

The reference person: a 200 x 450 px box in a 1280 x 720 image (a standing adult at 3-4 m from a Coral camera
at 720p), all 17 joints present with covariances of 1-20 px sigma, sequence number 123456, feedback used.
"""
import time
from typing import Any, Dict

import numpy as np

from . import wire

WIDTH, HEIGHT = 1280, 720
BOX_W, BOX_H = 200.0, 450.0


def reference_persons(count: int, seed: int = 0, box=(BOX_W, BOX_H), size=(WIDTH, HEIGHT)) -> wire.Persons2D:
    rng = np.random.RandomState(seed)
    corner = rng.uniform([0, 0], [size[0] - box[0], size[1] - box[1]], (count, 2))
    boxes = np.concatenate([corner, corner + box], axis=1)
    joints = corner[:, None, :] + rng.uniform(0, 1, (count, 17, 2)) * box
    sx, sy = rng.uniform(1, 20, (2, count, 17))
    rho = rng.uniform(-0.9, 0.9, (count, 17))
    cov = np.stack([sx * sx, rho * sx * sy, sy * sy], axis=-1)
    return wire.Persons2D(boxes, rng.uniform(0.5, 1, count), np.arange(count) + 1, joints,
                          rng.uniform(0.3, 1, (count, 17)), cov)


def reference_frame(persons: wire.Persons2D, size=(WIDTH, HEIGHT)) -> wire.Frame2D:
    capture = 1_765_000_000_000_000_000
    return wire.Frame2D("cam1", 123456, capture, capture + 30_000_000, size[0], size[1], 7, 0x5EED1234,
                        {"capture": 0.4, "detect": 0.0, "pose": 4.5, "post": 0.3, "feedback": 0.2},
                        85_000_000, persons)


def _cov_matrices(cov: np.ndarray) -> np.ndarray:
    return np.stack([cov[..., [0, 1]], cov[..., [1, 2]]], axis=-2)


def _median_us(function, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        function()
        times.append(time.perf_counter() - start)
    return float(np.median(times) * 1e6)


def run(repeats: int = 300) -> Dict[str, Any]:
    sizes, errors, timings = {}, {}, {}
    for count in (1, 6):
        persons = reference_persons(count)
        frame = reference_frame(persons)
        data = wire.encode_frame2d(frame)
        sizes[str(count)] = len(data)
        decoded = wire.decode_frame2d(data).persons
        true_cov = _cov_matrices(persons.cov)
        cov_error = np.linalg.norm(_cov_matrices(decoded.cov) - true_cov, axis=(-2, -1)) / np.linalg.norm(true_cov, axis=(-2, -1))
        errors[str(count)] = {"coord_px": float(np.abs(decoded.joints - persons.joints).max()),
                              "cov_rel": float(cov_error.max())}
        timings[str(count)] = {"encode_us": _median_us(lambda f=frame: wire.encode_frame2d(f), repeats),
                               "decode_us": _median_us(lambda d=data: wire.decode_frame2d(d), repeats)}
    large = reference_frame(reference_persons(1, box=(500.0, 1000.0), size=(1920, 1080)), size=(1920, 1080))
    return {
        "frame2d_bytes": sizes,
        "frame2d_bytes_1080p_tall_person": len(wire.encode_frame2d(large)),
        "bytes_per_person_per_s_at_30hz": sizes["1"] * 30,
        "max_error": errors,
        "codec_us": timings,
    }
