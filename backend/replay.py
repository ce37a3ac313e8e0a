"""Offline replay: recorded 2D detections through the live service's code path (sync, then `Pipeline.step`),
on a simulated clock, with the feedback loop closed one frame later, as on the sensors.

Recorded detections are points, not heatmaps, so the sensors' heatmap fusion (paper eq. 5) cannot be rerun;
replay fuses feedback the way that fusion behaves on Gaussians: matched persons (Hungarian on 1 - IoU of the
boxes, IoU >= min_iou) get, per joint present in both, the product of the detection's and the feedback's
Gaussians. Joints the detector missed stay missed.
"""
from typing import Callable, Dict, Iterator, Optional, Tuple

import numpy as np
from edgepose.proto.wire import Frame2D, Persons2D
from scipy.optimize import linear_sum_assignment

from . import covariances
from .detections import Recording
from .pipeline import Pipeline, StepResult
from .sync import FrameSync

EPOCH_NS = 1_000_000_000   # frame 0's capture time on the simulated clock (the wire needs positive times)


def box_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """IoU (A, B) of boxes (A, 4) and (B, 4), x0, y0, x1, y1."""
    lo = np.maximum(a[:, None, :2], b[None, :, :2])
    hi = np.minimum(a[:, None, 2:], b[None, :, 2:])
    inter = np.prod(np.clip(hi - lo, 0, None), axis=-1)
    area_a, area_b = (np.prod(np.clip(x[:, 2:] - x[:, :2], 0, None), axis=-1) for x in (a, b))
    return inter / np.maximum(area_a[:, None] + area_b[None, :] - inter, 1e-9)


def fuse_feedback(det: Persons2D, fb: Persons2D, *, min_iou: float = 0.4) -> Persons2D:
    """Detections with matched feedback fused in: per joint, the product of the two Gaussians."""
    if not len(det.ids) or not len(fb.ids):
        return det
    iou = box_iou(det.boxes, fb.boxes)
    rows, cols = linear_sum_assignment(1.0 - iou)
    ok = iou[rows, cols] >= min_iou
    rows, cols = rows[ok], cols[ok]
    both = (det.conf[rows] > 0) & (fb.conf[cols] > 0)
    info_d = np.linalg.inv(covariances.unpack(det.cov[rows]) + 1e-9 * np.eye(2))
    info_f = np.linalg.inv(covariances.unpack(fb.cov[cols]) + 1e-9 * np.eye(2))
    cov = np.linalg.inv(info_d + info_f)
    mean = np.einsum("...ab,...b->...a", cov, np.einsum("...ab,...b->...a", info_d, det.joints[rows])
                     + np.einsum("...ab,...b->...a", info_f, fb.joints[cols]))
    joints, packed = det.joints.copy(), det.cov.copy()
    joints[rows] = np.where(both[..., None], mean, det.joints[rows])
    packed[rows] = np.where(both[..., None], covariances.pack(cov), det.cov[rows])
    return det._replace(joints=joints, cov=packed)


def replay(recording: Recording, pipeline: Pipeline, *, fps: float, feedback: bool = True,
           progress: Optional[Callable[[int, int], None]] = None) -> Iterator[Tuple[int, StepResult]]:
    """Yield (frame index, step result) for each recorded frame; the clock advances 1/fps per frame."""
    if not fps > 0:
        raise ValueError(f"fps {fps!r}: must be a positive number of frames per second")
    period_ns = int(round(1e9 / fps))
    cameras = list(pipeline.sensor_ids)
    sync = FrameSync(cameras, max_skew_ns=period_ns // 2, sensor_timeout_ns=1 << 62)
    last: Dict[str, Persons2D] = {}
    for k, detections in enumerate(recording.frames):
        now = EPOCH_NS + k * period_ns
        for name in cameras:
            persons = detections.get(name, Persons2D.empty())
            if feedback and name in last:
                persons = fuse_feedback(persons, last[name])
            width, height = pipeline.cameras[name].size
            sync.push(Frame2D(sensor_id=name, seq=k, capture_ns=now, send_ns=now, width=width, height=height,
                              config_version=0, model_set_id=0, stage_ms={},
                              feedback_age_ns=0 if feedback and name in last else None, persons=persons), now)
        frame_set = sync.pop(now, flush=True)
        result = pipeline.step(frame_set, now_ns=now)
        last = {sid: fb.persons for sid, fb in result.feedback.items()}
        if progress is not None:
            progress(k + 1, len(recording.frames))
        yield k, result

