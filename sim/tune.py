"""`edgepose tune-feedback`: the feedback gains (paper eq. 5) with the lowest 3D MPJPE on the simulator, found
by hyperopt's TPE as the paper did. Each trial is a short closed loop, live (`demo.run_closed_loop`) or in
simulated time (`lockstep`).

The search space keeps alpha + beta < 1: alpha in [0, 0.3] and beta a share in [0, 0.95] of what is left,
beta = share * (1 - alpha), so every proposal is a valid pair. One run without feedback on the same scene
gives the baseline the gains are to beat.
"""
import logging
import sys
import tempfile
from typing import Dict

import numpy as np
from edgepose.backend.progress import Progress
from hyperopt import STATUS_OK, Trials, fmin, hp, tpe

from .demo import LoopOptions, SceneSpec, ground_truth, run_closed_loop
from .demo_main import WARMUP_S
from .demo_report import run_figures
from .lockstep import run_lockstep

# MPJPE (mm) charged to a trial whose run published no matched pose: worse than any real run.
NO_POSES_MM = 1000.0


def tune_gains(spec: SceneSpec, trials: int = 12, seed: int = 0, sim_time: bool = False) -> Dict[str, object]:
    """The best (alpha, beta) after `trials` closed-loop runs on `spec` (live, or with `sim_time` in simulated
    time: `lockstep.run_lockstep`), and every trial's figures."""
    run = run_lockstep if sim_time else run_closed_loop
    scene, nets = ground_truth(spec)
    history = []
    logging.getLogger("hyperopt").setLevel(logging.WARNING)

    def mpjpe(options: LoopOptions) -> float:
        with tempfile.TemporaryDirectory(prefix="edgepose-tune-") as workdir:
            record = run(spec, options, workdir)
        return float(run_figures(record, scene, nets, WARMUP_S)["mpjpe_mm"]["average"])

    def objective(params):
        alpha = float(params["alpha"])
        beta = float(params["share"]) * (1.0 - alpha)
        error = mpjpe(LoopOptions(alpha=alpha, beta=beta))
        history.append({"alpha": alpha, "beta": beta, "mpjpe_mm": error if np.isfinite(error) else None})
        progress(len(history) + 1, trials + 1)
        sys.stderr.write("tune-feedback: trial %d/%d alpha %.3f beta %.3f: MPJPE %.1f mm\n"
                         % (len(history), trials, alpha, beta, error))
        return {"loss": error if np.isfinite(error) else NO_POSES_MM, "status": STATUS_OK}

    progress = Progress("tune-feedback")
    progress(0, trials + 1)
    baseline = mpjpe(LoopOptions(feedback=False))
    progress(1, trials + 1)
    space = {"alpha": hp.uniform("alpha", 0.0, 0.3), "share": hp.uniform("share", 0.0, 0.95)}
    fmin(objective, space, algo=tpe.suggest, max_evals=int(trials), trials=Trials(),
         rstate=np.random.default_rng(seed), show_progressbar=False)
    best = min(history, key=lambda t: NO_POSES_MM if t["mpjpe_mm"] is None else t["mpjpe_mm"])
    return dict(best, trials=history, without_feedback_mpjpe_mm=baseline if np.isfinite(baseline) else None,
                scene=dict(rig=spec.rig, persons=spec.persons, seconds=spec.seconds,
                                                 fps=spec.fps, seed=spec.seed))
