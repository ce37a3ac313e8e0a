"""Offline replay: recorded 2D detections through the live service's code path (sync, then `Pipeline.step`),
on a simulated clock, with the feedback loop closed one frame later, as on the sensors: a frame uses the
feedback of the step before it when fresh for its capture time (device.feedback.is_fresh) and reports its age,
from which the backend learns to predict one frame ahead.

Recorded detections are points, not heatmaps, so the sensors' heatmap fusion (paper eq. 5) cannot be rerun;
replay fuses feedback by the sensor's rules on Gaussians (`feedback_rules`): matched persons (Hungarian on
1 - IoU of the boxes, IoU >= min_iou) get, per joint present in both, the product of the detection's and the
feedback's Gaussians as the fused peak, clearly seen joints protected from distant feedback and seen joints
placed at the detection near that peak (the sensor's snap), so a detection that agrees with the prediction
is left as it is. Joints the detector missed stay missed.
"""
import functools
import time
from typing import Callable, Dict, Iterator, List, Optional, Sequence, Tuple

import numpy as np
from edgepose.device.feedback import feedback_age_ns, is_fresh
from edgepose.proto.wire import Feedback2D, Frame2D, Persons2D
from scipy.optimize import linear_sum_assignment

from .detections import Recording, frame_period_ns
from .feedback_rules import SensorFeedbackRules, fuse_joints, heatmap_px, sensor_feedback_rules
from .jit import kernel
from .pipeline import Pipeline, StepResult
from .sync import FrameSync

EPOCH_NS = 1_000_000_000   # frame 0's capture time on the simulated clock (the wire needs positive times)


@functools.lru_cache(maxsize=1)
def default_rules() -> SensorFeedbackRules:
    """The sensor's rules with the sensor config's defaults (parsed once)."""
    return sensor_feedback_rules()


@kernel
def _box_iou(det_boxes, det_start, fb_boxes, fb_start):
    """IoU (V, max detections, max feedback persons) of each view's detection boxes (det_boxes[det_start[v]:
    det_start[v + 1]]) with its feedback boxes, boxes x0, y0, x1, y1; 0 beyond each view's own."""
    V = len(det_start) - 1
    most_det, most_fb = 1, 1
    for v in range(V):
        most_det = max(most_det, det_start[v + 1] - det_start[v])
        most_fb = max(most_fb, fb_start[v + 1] - fb_start[v])
    iou = np.zeros((V, most_det, most_fb))
    for v in range(V):
        for i in range(det_start[v + 1] - det_start[v]):
            a = det_boxes[det_start[v] + i]
            area_a = _clipped(a[2] - a[0]) * _clipped(a[3] - a[1])
            for k in range(fb_start[v + 1] - fb_start[v]):
                b = fb_boxes[fb_start[v] + k]
                inter = (_clipped(min(a[2], b[2]) - max(a[0], b[0]))
                         * _clipped(min(a[3], b[3]) - max(a[1], b[1])))
                area_b = _clipped(b[2] - b[0]) * _clipped(b[3] - b[1])
                iou[v, i, k] = inter / max(area_a + area_b - inter, 1e-9)
    return iou


@kernel
def _clipped(x: float) -> float:
    """x clipped below at 0 (NaN stays NaN, as np.clip)."""
    return 0.0 if x < 0.0 else x


def fuse_feedback(det: Persons2D, fb: Persons2D, *, min_iou: float = 0.4,
                  rules: Optional[SensorFeedbackRules] = None) -> Persons2D:
    """Detections with matched feedback fused in by the sensor's rules (`feedback_rules`; None: the defaults)."""
    return fuse_feedback_views([det], [fb], min_iou=min_iou, rules=rules)[0]


def fuse_feedback_views(dets: Sequence[Persons2D], fbs: Sequence[Optional[Persons2D]], *,
                        min_iou: float = 0.4, rules: Optional[SensorFeedbackRules] = None) -> List[Persons2D]:
    """`fuse_feedback` of each view's detections with its feedback (None: none), all views at once: one box
    IoU kernel over all views, one Hungarian assignment per view, the sensor's rules on every matched joint of
    every view (a 64-camera frame costs a few calls, not 64 times them)."""
    both = [v for v, (det, fb) in enumerate(zip(dets, fbs)) if fb is not None and len(det.ids) and len(fb.ids)]
    if not both:
        return list(dets)
    det_parts, fb_parts = [dets[v] for v in both], [fbs[v] for v in both]
    det_start = np.cumsum([0] + [len(d.ids) for d in det_parts])
    fb_start = np.cumsum([0] + [len(f.ids) for f in fb_parts])
    det_boxes, det_joints, det_conf, det_cov = (np.concatenate([getattr(d, k) for d in det_parts])
                                                for k in ("boxes", "joints", "conf", "cov"))
    fb_boxes, fb_joints, fb_conf, fb_cov = (np.concatenate([getattr(f, k) for f in fb_parts])
                                            for k in ("boxes", "joints", "conf", "cov"))
    iou = _box_iou(det_boxes, det_start, fb_boxes, fb_start)
    rows, cols = [], []
    for i, (d, f) in enumerate(zip(det_parts, fb_parts)):
        view_iou = iou[i, :len(d.ids), :len(f.ids)]
        r, c = linear_sum_assignment(1.0 - view_iou)
        ok = view_iou[r, c] >= min_iou
        rows.append(r[ok] + det_start[i])
        cols.append(c[ok] + fb_start[i])
    rows, cols = np.concatenate(rows), np.concatenate(cols)
    pair, joint = np.nonzero((det_conf[rows] > 0) & (fb_conf[cols] > 0))   # the joints present in both
    det_at, fb_at = (rows[pair], joint), (cols[pair], joint)
    rules = default_rules() if rules is None else rules
    cell = heatmap_px(det_boxes[rows[pair]], rules)
    fused = fuse_joints(det_joints[det_at], det_cov[det_at], det_conf[det_at], fb_joints[fb_at], fb_cov[fb_at],
                        fb_conf[fb_at], cell, rules)
    joints, packed, conf = det_joints.copy(), det_cov.copy(), det_conf.copy()
    joints[det_at], packed[det_at], conf[det_at] = fused
    out = list(dets)
    for i, v in enumerate(both):
        lo, hi = det_start[i], det_start[i + 1]
        out[v] = dets[v]._replace(joints=joints[lo:hi], conf=conf[lo:hi], cov=packed[lo:hi])
    return out


class ReplayCosts:
    """Seconds per stage of a replay, summed over its frames: "read" (the next frame: waiting for the reader,
    or reading it in line), "feedback" (fusing last step's feedback into the detections), "sync" (Frame2D
    messages through `FrameSync`), "fusion" (`Pipeline.step`), and what the caller adds (e.g. "write")."""

    def __init__(self):
        self.seconds: Dict[str, float] = {}
        self.frames = 0

    def add(self, stage: str, seconds: float) -> None:
        self.seconds[stage] = self.seconds.get(stage, 0.0) + seconds

    def lap(self, stage: str, since: float) -> float:
        """Count the time from `since` (a `time.perf_counter` reading) to now to `stage`; returns now."""
        now = time.perf_counter()
        self.add(stage, now - since)
        return now

    def per_frame_ms(self) -> Dict[str, float]:
        """Mean milliseconds per frame of each stage, and their sum as "total"."""
        frames = max(self.frames, 1)
        out = {stage: round(1e3 * s / frames, 2) for stage, s in self.seconds.items()}
        out["total"] = round(1e3 * sum(self.seconds.values()) / frames, 2)
        return out


def replay(recording: Recording, pipeline: Pipeline, *, fps: float, feedback: bool = True,
           progress: Optional[Callable[[int, int], None]] = None,
           costs: Optional[ReplayCosts] = None) -> Iterator[Tuple[int, StepResult]]:
    """Yield (frame index, step result) for each recorded frame; the clock advances 1/fps per frame. The
    frames are iterated once, in order (a `read_ahead.ReadAhead` reads them meanwhile); `costs` collects
    the seconds of each stage."""
    period_ns = frame_period_ns(fps)
    cameras = list(pipeline.sensor_ids)
    sizes = [pipeline.cameras[name].size for name in cameras]
    sync = FrameSync(cameras, max_skew_ns=period_ns // 2, sensor_timeout_ns=1 << 62)
    costs = ReplayCosts() if costs is None else costs
    total = len(recording.frames)
    last: Dict[str, Feedback2D] = {}
    nobody = Persons2D.empty()
    max_age_s = default_rules().max_age_s
    t = time.perf_counter()
    for k, detections in enumerate(recording.frames):
        t = costs.lap("read", t)
        now = EPOCH_NS + k * period_ns
        persons = [detections.get(name, nobody) for name in cameras]
        fresh = {name: fb for name, fb in last.items() if is_fresh(fb.target_ns, now, max_age_s=max_age_s)}
        if fresh:
            persons = fuse_feedback_views(persons, [fresh[name].persons if name in fresh else None for name in cameras])
        t = costs.lap("feedback", t)
        for name, (width, height), view in zip(cameras, sizes, persons):
            age = feedback_age_ns(fresh[name].target_ns, now) if name in fresh else None
            sync.push(Frame2D(sensor_id=name, seq=k, capture_ns=now, send_ns=now, width=width, height=height,
                              config_version=0, model_set_id=0, stage_ms={}, feedback_age_ns=age, persons=view), now)
        frame_set = sync.pop(now, flush=True)
        t = costs.lap("sync", t)
        result = pipeline.step(frame_set, now_ns=now)
        last = dict(result.feedback) if feedback else {}
        t = costs.lap("fusion", t)
        costs.frames += 1
        if progress is not None:
            progress(k + 1, total)
        yield k, result
        t = time.perf_counter()
