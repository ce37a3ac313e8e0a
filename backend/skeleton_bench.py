"""`edgepose bench skeleton`: time the skeleton model (graph build, LM, marginals) per person on walking
persons from backend.synthetic with noisy triangulations, warm-started from the previous frame as in the
service, with the compiled batched solver ("numpy", the backend's default) or gtsam."""
import time
from typing import Dict

import numpy as np
from edgepose.proto.joints import NUM_JOINTS

from .pipeline import single_threaded_blas
from .skeleton_model import make_skeleton_model
from .synthetic import walking_persons


def run(persons: int = 6, frames: int = 60, noise_m: float = 0.03, iterations: int = 5, seed: int = 0,
        solver: str = "numpy") -> Dict[str, float]:
    """Median wall-clock milliseconds per person and per frame over `frames` frames of `persons` persons,
    the median CPU time per person (less sensitive to a busy machine), and the noise's and the fit's MPJPE
    (mm) so the timing is of a fit that works."""
    truth = walking_persons(persons, frames + 1, seed=seed)
    rs = np.random.RandomState(seed)
    measured = truth + rs.randn(*truth.shape) * noise_m
    cov = np.zeros(truth.shape[1:3] + (6,))
    cov[..., [0, 3, 5]] = noise_m ** 2
    conf = np.ones((persons, NUM_JOINTS))
    single_threaded_blas()
    model = make_skeleton_model(iterations=iterations, solver=solver)
    previous = model.fit(measured[0], cov, conf)
    wall, cpu, errors = [], [], []
    for k in range(1, frames + 1):
        start, start_cpu = time.perf_counter(), time.process_time()
        previous = model.fit(measured[k], cov, conf, previous.joints, previous.cov, previous.conf)
        wall.append(time.perf_counter() - start)
        cpu.append(time.process_time() - start_cpu)
        errors.append(np.linalg.norm(previous.joints - truth[k], axis=-1).mean())
    frame_ms = 1e3 * float(np.median(wall))
    return {
        "persons": persons, "frames": frames, "iterations": iterations, "solver": solver,
        "ms_per_frame": round(frame_ms, 3), "ms_per_person": round(frame_ms / persons, 3),
        "cpu_ms_per_person": round(1e3 * float(np.median(cpu)) / persons, 3),
        "mpjpe_input_mm": round(1e3 * float(np.linalg.norm(measured[1:] - truth[1:], axis=-1).mean()), 1),
        "mpjpe_fit_mm": round(1e3 * float(np.mean(errors)), 1),
    }
