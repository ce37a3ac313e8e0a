"""The demo's figures from what a closed-loop run put on the wire, against the simulator's ground truth.

- 2D JDR (paper Table I): every Frame2D a sensor sent, against that camera's true joints of the same scene
  frame (half head size; a true person no detection matches counts as all joints missed);
- 3D MPJPE per joint class (Table II), recall and the error of each frame, from the published Skeletons3D;
- latency: capture to feedback received (the feedback's frame set capture time = target_ns - delay_ns, to
  its arrival on the loopback PUB the sensors read) and capture to Skeletons3D received;
- bytes per person per second on the wire: each sensor's Frame2D bytes per second over the mean number of
  persons it sent, averaged over sensors; and the same for the backend's Feedback2D to each sensor.
The first `warmup_s` of each run are left out (tracks start, feedback is not there yet).
"""
from typing import Dict, List, Sequence

import numpy as np
from edgepose.backend.evaluate import evaluate_scene, jdr_of_detections
from edgepose.backend.metrics import head_size_px, joint_errors, match_persons
from edgepose.proto.wire import decode_feedback2d, decode_frame2d, decode_skeletons3d

from .demo import RunRecord, frame_index
from .scene import Scene
from .sensor_model import SimulatedPoseNet

CLASSES = ("hips", "knees", "ankles", "shoulders", "elbows", "wrists", "average")  # the paper's column order


def skeleton_poses(record: RunRecord, first_frame: int = 0) -> Dict[int, np.ndarray]:
    """Published 3D poses per scene frame (>= first_frame): {frame: (M, 17, 3)}, NaN for absent joints."""
    poses = {}
    for _, payload in record.skeletons:
        sk = decode_skeletons3d(payload)
        k = int(frame_index(sk.time_ns, record.start_ns, record.spec.fps))
        if k >= first_frame:
            poses[k] = np.where(sk.conf[..., None] > 0, sk.joints, np.nan)
    return poses


def mpjpe_over_time(poses: Dict[int, np.ndarray], gt_joints: np.ndarray, fps: float, match_m: float = 0.5
                    ) -> Dict[str, List[float]]:
    """Per published frame: time (s) and the mean joint error (mm) over persons matched to the ground truth."""
    times, errors = [], []
    for k in sorted(poses):
        if not 0 <= k < len(gt_joints):
            continue
        pairs = match_persons(poses[k], gt_joints[k], max_distance=match_m)
        if pairs:
            err = joint_errors(np.stack([poses[k][m] for _, m in pairs]), np.stack([gt_joints[k][g] for g, _ in pairs]))
            times.append(k / fps)
            errors.append(1000.0 * float(np.nanmean(err)))
    return {"t_s": times, "mpjpe_mm": errors}


def jdr_2d(frames, nets: Sequence[SimulatedPoseNet], start_ns: int, fps: float, first_frame: int = 0
           ) -> Dict[str, object]:
    """JDR per joint class of the sent Frame2D (decoded) against each camera's ground truth."""
    by_name = {net.camera.name: net for net in nets}
    samples = []
    for frame in frames:
        net = by_name.get(frame.sensor_id)
        k = int(frame_index(frame.capture_ns, start_ns, fps))
        if net is None or not first_frame <= k < net.frames:
            continue
        view = net.view(k)
        samples.append((frame.persons.joints, frame.persons.conf, view.pixels, view.in_image,
                        head_size_px(net.scene.joints[k], net.camera)))
    if not samples:
        return dict({c: float("nan") for c in CLASSES}, persons=0, matched=0)
    return jdr_of_detections(samples)


def _percentiles_ms(values_ns: List[int]) -> Dict[str, float]:
    if not values_ns:
        return {"median": float("nan"), "p90": float("nan"), "count": 0}
    v = np.asarray(values_ns, dtype=np.float64) / 1e6
    return {"median": float(np.median(v)), "p90": float(np.percentile(v, 90)), "count": int(len(v))}


def _bytes_per_person_s(sizes: Dict[str, List[int]], persons: Dict[str, List[int]], seconds: float) -> float:
    """Mean over streams of (bytes per second) / (mean persons per message)."""
    rates = [sum(sizes[s]) / seconds / max(np.mean(persons[s]), 1e-9) for s in sizes if np.mean(persons[s]) > 0]
    return float(np.mean(rates)) if rates else float("nan")


def wire_figures(record: RunRecord, first_frame: int = 0) -> Dict[str, object]:
    """Latencies, feedback use, bytes per person per second and achieved frame rate of one run."""
    fps, start = record.spec.fps, record.start_ns
    frames = [decode_frame2d(p) for _, p in record.frames]
    window = [(f, len(p)) for f, (_, p) in zip(frames, record.frames) if frame_index(f.capture_ns, start, fps) >= first_frame]
    seconds = max(record.spec.seconds - first_frame / fps, 1e-9)
    up_sizes, up_persons = {}, {}
    for f, size in window:
        up_sizes.setdefault(f.sensor_id, []).append(size)
        up_persons.setdefault(f.sensor_id, []).append(len(f.persons.ids))
    feedback_latency, down_sizes, down_persons = [], {}, {}
    for received_ns, payload in record.feedback:
        fb = decode_feedback2d(payload)
        capture_ns = fb.target_ns - fb.delay_ns
        if frame_index(capture_ns, start, fps) < first_frame:
            continue
        feedback_latency.append(received_ns - capture_ns)
        down_sizes.setdefault(fb.sensor_id, []).append(len(payload))
        down_persons.setdefault(fb.sensor_id, []).append(len(fb.persons.ids))
    skeleton_latency = [received_ns - decode_skeletons3d(p).time_ns for received_ns, p in record.skeletons]
    used = [f.feedback_age_ns is not None for f, _ in window]
    ages = [f.feedback_age_ns for f, _ in window if f.feedback_age_ns is not None]
    return {
        "latency_ms": {"capture_to_feedback": _percentiles_ms(feedback_latency),
                       "capture_to_skeletons": _percentiles_ms(skeleton_latency),
                       "feedback_age_at_use": _percentiles_ms(ages)},
        "feedback_used_fraction": float(np.mean(used)) if used else 0.0,
        "bytes_per_person_per_s": {"frame2d": _bytes_per_person_s(up_sizes, up_persons, seconds),
                                   "feedback2d": _bytes_per_person_s(down_sizes, down_persons, seconds)},
        "sensor_fps": float(np.mean([len(v) for v in up_sizes.values()]) / seconds) if up_sizes else 0.0,
    }


def run_figures(record: RunRecord, scene: Scene, nets: Sequence[SimulatedPoseNet], warmup_s: float = 1.0
                ) -> Dict[str, object]:
    """Every figure of one run (JSON-ready; NaN as None is left to the writer)."""
    first = int(round(warmup_s * record.spec.fps))
    frames = [decode_frame2d(p) for _, p in record.frames]
    poses = skeleton_poses(record, first)
    out = {"frames_2d": len(frames), "skeleton_messages": len(record.skeletons),
           "jdr_2d": jdr_2d(frames, nets, record.start_ns, record.spec.fps, first),
           "error_over_time": mpjpe_over_time(poses, scene.joints, scene.fps)}
    if poses and any(len(p) for p in poses.values()):
        result = evaluate_scene(poses, scene.joints)
        out.update(mpjpe_mm=result["mpjpe_mm"], recall=result["recall"], pcp=result["pcp"]["average"])
    else:
        out.update(mpjpe_mm={k: float("nan") for k in CLASSES}, recall=0.0, pcp=float("nan"))
    out.update(wire_figures(record, first))
    out["sensor_counters"] = record.sensor_stats
    return out
