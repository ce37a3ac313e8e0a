"""One backend step over a frame set: association -> triangulation (+UT) -> skeleton model -> tracking ->
prediction + reprojection -> encoded Feedback2D per sensor and Skeletons3D, with per-stage times.

This is the one code path of the live service, replay and `edgepose bench backend`; they differ only in where
frame sets come from and where the messages go.
"""
import time
from dataclasses import dataclass
from typing import Any, Callable, Dict, Optional, Sequence

import numpy as np
import threadpoolctl
from edgepose.proto.camera import Camera, CameraRig
from edgepose.proto.wire import Feedback2D, Frame2D, Skeletons3D, encode_feedback2d_many, encode_skeletons3d

from .association import CONFIG_KEYS as ASSOCIATION_KEYS
from .association import associate, gather
from .bone_lengths import BoneLearning
from .left_right import SwapCheck, undo_swaps
from .prediction import DelayEstimator, reproject
from .skeleton_model import make_skeleton_model
from .sync import FrameSet
from .tracking import Tracker
from .triangulation import Refinement, triangulate

STAGES = ("association", "triangulation", "skeleton_model", "tracking", "prediction", "encoding")


@dataclass
class StepResult:
    """What one step produced: the 3D persons, one feedback per sensor (none with feedback off), their encoded
    messages and the milliseconds each stage took (keys STAGES plus "total")."""

    skeletons: Skeletons3D
    skeletons_payload: bytes
    feedback: Dict[str, Feedback2D]
    feedback_payloads: Dict[str, bytes]
    timings_ms: Dict[str, float]


class Pipeline:
    """The fusion state (tracks, delay estimate) and the step over frame sets.

    Parameters are the config's (``proto.config_backend``): association gate (normalised image units), min_conf,
    min_views; triangulation outlier_px, ut_kappa, its `refinement` and the left/right `swap_check` before it;
    skeleton model on/off, iterations and solver (numpy or gtsam, see ``make_skeleton_model``), motion_prior,
    motion_fusion and motion_sigma_scale (the track's prediction as a factor, ``Tracker``), `bone_learning` (each track's own
    bone lengths as the graph's priors, ``bone_lengths``); tracking max_age_s, min_hits, gate_m,
    max_unseen_s; prediction velocity_frames, default_delay_s, noise_m; feedback on/off.
    `clock` times the stages (seconds; the benchmark passes time.thread_time for CPU time). With
    `track_proposals` the tracks' predictions go to ``associate``; `association_options` are its other
    keywords (``association.CONFIG_KEYS``). Without `encode` the step leaves the messages unencoded (empty
    payloads): replay of recorded detections writes the skeletons as JSON and sends nothing.
    """

    def __init__(self, cameras: Sequence[Camera], *, gate: float = 0.05, min_conf: float = 0.3,
                 min_views: int = 2, outlier_px: float = 30.0, ut_kappa: float = 0.5,
                 skeleton_model: bool = True, iterations: int = 5, skeleton_solver: str = "numpy",
                 motion_prior: bool = True, motion_fusion: str = "intersection", motion_sigma_scale: float = 1.0,
                 max_unseen_s: float = 0.5,
                 max_age_s: float = 1.0, min_hits: int = 3, gate_m: float = 0.5, velocity_frames: int = 3,
                 default_delay_s: float = 0.1,
                 noise_m: float = 0.12, feedback: bool = True, clock: Callable[[], float] = time.perf_counter,
                 refinement: Refinement = Refinement(), swap_check: SwapCheck = SwapCheck(),
                 track_proposals: bool = True, association_options: Optional[Dict[str, Any]] = None,
                 encode: bool = True, bone_learning: BoneLearning = BoneLearning()):
        self.rig = CameraRig(cameras)
        self.cameras: Dict[str, Camera] = {c.name: c for c in cameras}
        self.sensor_ids = tuple(self.cameras)
        self.gate, self.min_conf, self.min_views = gate, min_conf, min_views
        self.track_proposals, self.association_options = track_proposals, dict(association_options or {})
        self.outlier_px, self.ut_kappa = outlier_px, ut_kappa
        self.refinement, self.swap_check = refinement.checked(), swap_check.checked()
        self.model = make_skeleton_model(enabled=skeleton_model, iterations=iterations, solver=skeleton_solver,
                                         motion_prior=motion_prior, motion_fusion=motion_fusion)
        self.tracker = Tracker(max_age_s=max_age_s, min_hits=min_hits, gate_m=gate_m,
                               velocity_frames=velocity_frames, noise_m=noise_m, max_unseen_s=max_unseen_s,
                               motion_sigma_scale=motion_sigma_scale, bone_learning=bone_learning)
        self.delay = DelayEstimator(default_s=default_delay_s)
        self.feedback_enabled, self.encode = feedback, encode
        self.clock = clock

    def step(self, frame_set: FrameSet, *, now_ns: Optional[int] = None) -> StepResult:
        """Fuse one frame set; `now_ns` (default: the wall clock) is the time the messages go out."""
        clock = self.clock
        times: Dict[str, float] = {}
        t0 = t = clock()

        def lap(stage: str) -> None:
            nonlocal t
            t1 = clock()
            times[stage] = times.get(stage, 0.0) + (t1 - t) * 1e3
            t = t1

        now = time.time_ns() if now_ns is None else now_ns
        # In calibration order whatever order the sync found them in: the fusion's tie-breaks and sums then
        # do not depend on which sensor happened to connect first, and a replay steps exactly like the live run.
        order = sorted((self.rig.index(sid), sid) for sid in frame_set.frames)
        frames: Dict[str, Frame2D] = {sid: frame_set.frames[sid] for _, sid in order}
        views = [view for view, _ in order]
        persons = [f.persons for f in frames.values()]
        predicted = None
        if self.track_proposals and self.tracker.tracks:   # the tracks look for themselves first
            ahead = self.tracker.predict(frame_set.time_ns, published_only=False)[1]
            predicted = (ahead.joints, ahead.conf)
        groups = associate(self.rig, views, persons, gate=self.gate, min_conf=self.min_conf,
                           min_views=self.min_views, predicted=predicted, **self.association_options)
        lap("association")
        detections = gather(groups, views, persons, len(self.rig))
        if self.swap_check.enabled:
            detections = undo_swaps(self.rig, *detections, min_conf=self.min_conf, check=self.swap_check)[:3]
        detections = self._without_echoes(detections, views, frames.values())
        tri = triangulate(self.rig, *detections, min_conf=self.min_conf, outlier_px=self.outlier_px,
                          ut_kappa=self.ut_kappa, min_views=self.min_views, refinement=self.refinement)
        valid = tri.valid
        joints = np.where(valid[..., None], tri.points, 0.0)
        cov = np.where(valid[..., None], tri.cov, 0.0)
        lap("triangulation")
        time_ns = frame_set.time_ns
        matches = self.tracker.match(time_ns, joints, tri.conf)
        lap("tracking")
        fitted = self.model.fit(joints, cov, tri.conf, *self.tracker.predict_for(matches, time_ns),
                                bones=self.tracker.bones_for(matches))
        lap("skeleton_model")
        ids = self.tracker.update(time_ns, *fitted, matches=matches, measured=valid, triangulated=(joints, cov))
        out = ids >= 0
        lap("tracking")
        feedback: Dict[str, Feedback2D] = {}
        if self.feedback_enabled:
            self.delay.observe_latency(time_ns, now)
            for sid, f in frames.items():
                self.delay.observe_feedback_age(sid, f.capture_ns, f.feedback_age_ns, now)
            plans = [self.delay.plan(sid, time_ns, now) for sid in self.sensor_ids]   # (target_ns, delay_ns)
            predicted = {target: self.tracker.predict(target) for target in {target for target, _ in plans}}
            track_ids = next(iter(predicted.values()))[0]
            if len(predicted) == 1:     # the usual case: one horizon for all sensors
                ahead = next(iter(predicted.values()))[1]
            else:
                ahead = [np.stack([predicted[target][1][i] for target, _ in plans]) for i in range(3)]
            in_views = reproject(self.rig, *ahead, track_ids, kappa=self.ut_kappa)
            for sid, (target, delay), persons in zip(self.sensor_ids, plans, in_views):
                feedback[sid] = Feedback2D(sensor_id=sid, target_ns=target, send_ns=now, delay_ns=delay,
                                           persons=persons)
        lap("prediction")
        skeletons = Skeletons3D(time_ns=time_ns, capture_ns={s: f.capture_ns for s, f in frames.items()},
                                ids=ids[out], joints=fitted.joints[out], cov=fitted.cov[out],
                                conf=fitted.conf[out])
        payloads = dict(zip(feedback, encode_feedback2d_many(list(feedback.values())))) if self.encode else {}
        skeletons_payload = encode_skeletons3d(skeletons) if self.encode else b""
        lap("encoding")
        times["total"] = (t - t0) * 1e3
        return StepResult(skeletons, skeletons_payload, feedback, payloads, times)

    def _without_echoes(self, detections, views: Sequence[int], frames) -> tuple:
        """The gathered detections with the weak joints (confidence at most min_conf) of the views that fused
        feedback set to confidence 0. The sensor's rules put a joint its net does not see (below
        heatmap.valid_threshold) where the feedback puts it: that is our own prediction echoed, not evidence,
        and the refinement's weak views (``Refinement.weak_min_conf``) must not count it again. The replay's
        emulation of those rules keeps such a joint's recorded confidence, so this is where it acts; a live
        sensor publishes one only above valid_threshold, which at the defaults is also min_conf."""
        fed = np.zeros(len(self.rig), dtype=bool)
        fed[views] = [f.feedback_age_ns is not None for f in frames]
        if not fed.any() or not self.refinement.weak_min_conf < self.min_conf:
            return detections
        joints, conf, cov = detections
        return joints, np.where(fed & (conf <= self.min_conf), 0.0, conf), cov


def single_threaded_blas() -> None:
    """Limit the process's BLAS/LAPACK to one thread. The backend's matrices are small: on the 2-core machine
    (load 3-5) BLAS threads only spin and contend; one thread made `edgepose bench backend` at 16 cameras /
    6 persons 2.5x faster in wall time (86 -> 34 ms), and thread CPU time then counts all the work."""
    threadpoolctl.threadpool_limits(limits=1, user_api="blas")


def pipeline_from_config(cameras: Sequence[Camera], config: Dict[str, Any], **overrides) -> Pipeline:
    """The Pipeline a backend config (`edgepose.proto.config.load_backend_config`) describes; `overrides`
    replace single keyword arguments (replay's ablation switches)."""
    a, tr, sm = config["association"], config["triangulation"], config["skeleton_model"]
    tk, pr = config["tracking"], config["prediction"]
    kwargs = dict(gate=a["gate"], min_conf=a["min_conf"], min_views=a["min_views"], outlier_px=tr["outlier_px"],
                  ut_kappa=tr["ut_kappa"], skeleton_model=sm["enabled"], iterations=sm["iterations"],
                  skeleton_solver=sm["solver"], motion_prior=sm["motion_prior"], motion_fusion=sm["motion_fusion"],
                  motion_sigma_scale=sm["motion_sigma_scale"], max_unseen_s=tk["max_unseen_s"],
                  max_age_s=tk["max_age_s"], min_hits=tk["min_hits"], gate_m=tk["gate_m"],
                  velocity_frames=pr["velocity_frames"], default_delay_s=pr["default_delay_s"],
                  noise_m=pr["noise_m"], feedback=config["feedback"]["enabled"],
                  refinement=Refinement(method=tr["method"], robust_loss=tr["robust_loss"],
                                        robust_scale=tr["robust_scale"], gate=tr["gate"],
                                        iterations=tr["iterations"], tolerance_m=tr["tolerance_m"],
                                        sigma_floor_px=tr["sigma_floor_px"],
                                        residual_scale=tr["residual_scale"],
                                        residual_prior_dof=tr["residual_prior_dof"],
                                        weak_min_conf=tr["weak_min_conf"]),
                  swap_check=SwapCheck(enabled=tr["swap_check"], ratio=tr["swap_ratio"],
                                       margin_px=tr["swap_margin_px"]),
                  track_proposals=a["track_proposals"], association_options={k: a[k] for k in ASSOCIATION_KEYS},
                  bone_learning=BoneLearning(enabled=sm["learn_bones"], natural_sigma_m=sm["bone_sigma_m"],
                                             sample_s=sm["bone_sample_s"], ratio_min=a["bone_ratio_min"],
                                             ratio_max=a["bone_ratio_max"], size_loading=sm["bone_size_loading"]))
    kwargs.update(overrides)
    return Pipeline(cameras, **kwargs)
