"""Offline replay: recorded 2D detections through the live service's code path (sync, then `Pipeline.step`),
on a simulated clock, with the feedback loop closed one frame later, as on the sensors.

Recorded detections are points, not heatmaps, so the sensors' heatmap fusion (paper eq. 5) cannot be rerun;
replay fuses feedback the way that fusion behaves on Gaussians: matched persons (Hungarian on 1 - IoU of the
boxes, IoU >= min_iou) get, per joint present in both, the product of the detection's and the feedback's
Gaussians. Joints the detector missed stay missed.
"""
import math
import time
from typing import Callable, Dict, Iterator, List, Optional, Sequence, Tuple

import numpy as np
from edgepose.proto.wire import Frame2D, Persons2D
from scipy.optimize import linear_sum_assignment

from .detections import Recording
from .jit import kernel
from .pipeline import Pipeline, StepResult
from .sync import FrameSync

EPOCH_NS = 1_000_000_000   # frame 0's capture time on the simulated clock (the wire needs positive times)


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


@kernel
def _inverse(a: float, b: float, c: float, d: float) -> tuple:
    """(ok, inverse entries) of [[a, b], [c, d]] with the arithmetic of LAPACK's dgesv on the identity, as
    `np.linalg.inv` calls it (partial pivoting, then multiplications by the pivots' reciprocals): the same
    bits; ok False for a singular matrix (a zero pivot, or an entry not finite)."""
    swap = abs(c) > abs(a)
    pivot, right, below, corner = (c, d, a, b) if swap else (a, b, c, d)
    s, n = (1.0, 0.0) if swap else (0.0, 1.0)   # the permuted identity's rows: (n, s) and (s, n)
    if pivot == 0.0:
        return False, 0.0, 0.0, 0.0, 0.0
    inv_pivot = 1.0 / pivot
    factor = below * inv_pivot
    rest = corner - factor * right
    if rest == 0.0:
        return False, 0.0, 0.0, 0.0, 0.0
    inv_corner = 1.0 / rest
    second0, second1 = (s - factor * n) * inv_corner, (n - factor * s) * inv_corner
    first0, first1 = (n - right * second0) * inv_pivot, (s - right * second1) * inv_pivot
    ok = math.isfinite(first0) and math.isfinite(first1) and math.isfinite(second0) and math.isfinite(second1)
    return ok, first0, first1, second0, second1


@kernel
def _fuse_pairs(rows, cols, det_joints, det_conf, det_cov, fb_joints, fb_conf, fb_cov, joints, cov) -> bool:
    """In place in joints and cov (copies of det_joints (D, J, 2) and det_cov (D, J, 3)): for each matched
    pair (rows[p], cols[p]) and each joint present in both, the product of the detection's and the
    feedback's Gaussians (packed covariances xx, xy, yy, each widened by 1e-9 on the diagonal); products
    summed as np.einsum sums them (0 + first), so the bits of the numpy formulation. False (and stopped)
    at a singular matrix."""
    for p in range(len(rows)):
        r, f = rows[p], cols[p]
        for j in range(det_conf.shape[1]):
            if not (det_conf[r, j] > 0 and fb_conf[f, j] > 0):
                continue
            xy = det_cov[r, j, 1] + 0.0
            ok, d00, d01, d10, d11 = _inverse(det_cov[r, j, 0] + 1e-9, xy, xy, det_cov[r, j, 2] + 1e-9)
            xy = fb_cov[f, j, 1] + 0.0
            ok_f, f00, f01, f10, f11 = _inverse(fb_cov[f, j, 0] + 1e-9, xy, xy, fb_cov[f, j, 2] + 1e-9)
            ok_c, c00, c01, c10, c11 = _inverse(d00 + f00, d01 + f01, d10 + f10, d11 + f11)
            if not (ok and ok_f and ok_c):
                return False
            u, v = det_joints[r, j, 0], det_joints[r, j, 1]
            fu, fv = fb_joints[f, j, 0], fb_joints[f, j, 1]
            y0 = ((0.0 + d00 * u) + d01 * v) + ((0.0 + f00 * fu) + f01 * fv)
            y1 = ((0.0 + d10 * u) + d11 * v) + ((0.0 + f10 * fu) + f11 * fv)
            joints[r, j, 0], joints[r, j, 1] = (0.0 + c00 * y0) + c01 * y1, (0.0 + c10 * y0) + c11 * y1
            cov[r, j, 0], cov[r, j, 1], cov[r, j, 2] = 0.5 * (c00 + c00), 0.5 * (c01 + c10), 0.5 * (c11 + c11)
    return True


def fuse_feedback(det: Persons2D, fb: Persons2D, *, min_iou: float = 0.4) -> Persons2D:
    """Detections with matched feedback fused in: per joint, the product of the two Gaussians."""
    return fuse_feedback_views([det], [fb], min_iou=min_iou)[0]


def fuse_feedback_views(dets: Sequence[Persons2D], fbs: Sequence[Optional[Persons2D]], *,
                        min_iou: float = 0.4) -> List[Persons2D]:
    """`fuse_feedback` of each view's detections with its feedback (None: none), all views at once: one box
    IoU kernel over all views, one Hungarian assignment per view, one kernel for the Gaussian products of
    every matched pair of every view (a 64-camera frame costs a few calls, not 64 times them)."""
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
    joints, packed = det_joints.copy(), det_cov.copy()
    if not _fuse_pairs(np.concatenate(rows), np.concatenate(cols), det_joints, det_conf, det_cov,
                       fb_joints, fb_conf, fb_cov, joints, packed):
        raise np.linalg.LinAlgError("Singular matrix")
    out = list(dets)
    for i, v in enumerate(both):
        lo, hi = det_start[i], det_start[i + 1]
        out[v] = dets[v]._replace(joints=joints[lo:hi], cov=packed[lo:hi])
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
    if not fps > 0:
        raise ValueError(f"fps {fps!r}: must be a positive number of frames per second")
    period_ns = int(round(1e9 / fps))
    cameras = list(pipeline.sensor_ids)
    sizes = [pipeline.cameras[name].size for name in cameras]
    sync = FrameSync(cameras, max_skew_ns=period_ns // 2, sensor_timeout_ns=1 << 62)
    costs = ReplayCosts() if costs is None else costs
    total = len(recording.frames)
    last: Dict[str, Persons2D] = {}
    nobody = Persons2D.empty()
    t = time.perf_counter()
    for k, detections in enumerate(recording.frames):
        t = costs.lap("read", t)
        now = EPOCH_NS + k * period_ns
        persons = [detections.get(name, nobody) for name in cameras]
        fed = [feedback and name in last for name in cameras]
        if feedback:
            persons = fuse_feedback_views(persons, [last.get(name) for name in cameras])
        t = costs.lap("feedback", t)
        for name, (width, height), view, fed_back in zip(cameras, sizes, persons, fed):
            sync.push(Frame2D(sensor_id=name, seq=k, capture_ns=now, send_ns=now, width=width, height=height,
                              config_version=0, model_set_id=0, stage_ms={},
                              feedback_age_ns=0 if fed_back else None, persons=view), now)
        frame_set = sync.pop(now, flush=True)
        t = costs.lap("sync", t)
        result = pipeline.step(frame_set, now_ns=now)
        last = {sid: fb.persons for sid, fb in result.feedback.items()}
        t = costs.lap("fusion", t)
        costs.frames += 1
        if progress is not None:
            progress(k + 1, total)
        yield k, result
        t = time.perf_counter()
