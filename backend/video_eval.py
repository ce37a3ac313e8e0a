"""Accuracy of a video replay against an independent 2D reference of the same frames (OpenPose JSON per camera):
the 3D output reprojected into every view, and the sensors' own 2D, in pixels, mean and median per joint class.

Per view and frame, estimated persons are matched one to one to the reference persons (Hungarian on the mean
pixel distance over joints present in both, at most `match_px`); a reference joint at or above `min_conf`
is scored when its matched person has the joint, and counts as missed otherwise (`coverage`: the share
scored). Joint classes are the evaluation's (`edgepose.proto.joints.JOINT_CLASSES`) plus the head (nose,
eyes, ears), which the BlazePose net and OpenPose place differently more than any other class.
"""
import re
from pathlib import Path
from typing import Dict, Iterable, List, Sequence, Tuple

import numpy as np
from edgepose.proto.calibration import fitted_pixels
from edgepose.proto.camera import Camera
from edgepose.proto.joints import JOINT_CLASSES, JOINT_SETS, NUM_JOINTS

from .detections import DetectionsError, Recording, _openpose_file, match_cameras, persons_from_keypoints
from .evaluate import _json_ready, read_poses_jsonl
from .jsonl import JsonlWriter
from .metrics import joint_errors, match_persons
from .pipeline import pipeline_from_config
from .replay import replay

CLASSES = dict({"head": (0, 1, 2, 3, 4)}, **JOINT_CLASSES)
# Joints two nets define alike: the limbs' joints. Hips and the head are placed by each training set's own
# convention (BlazePose's hips sit 27 to 35 mm below OpenPose's in the body frame on the Pose2Sim demo), so a
# fixed offset there is a definition, not an error; reported beside the whole set.
DEFINED_ALIKE = (5, 6, 7, 8, 9, 10, 13, 14, 15, 16)
MATCH_PX = 200.0
_FRAME_NUMBER = re.compile(r"(\d+)(?:_keypoints)?$")

# Per view: rows of per-joint errors (R, 17) (NaN: not estimated) and which reference joints are scored (R, 17).
Scored = Dict[str, List[Tuple[np.ndarray, np.ndarray]]]


def json_ready(value):
    """The reports as JSON values (NaN as null)."""
    return _json_ready(value)


def load_reference(folder: str, cameras: Sequence[str], layout: str = "body25b") -> Dict[str, Dict[int, np.ndarray]]:
    """Camera name -> {video frame index: (P, 17, 3) u, v, confidence in COCO-17} from one sub-folder of
    OpenPose JSON per camera (cam01_json/cam01.0000.json or OpenPose's NAME_000000000000_keypoints.json: the
    number at the end of the file name is the frame index); joints at a coordinate 0 are absent
    (`without_missing_markers`)."""
    if layout not in JOINT_SETS:
        raise DetectionsError(f"layout {layout!r} is unknown: use one of {', '.join(sorted(JOINT_SETS))}")
    root = Path(folder)
    subs = {p.name: sorted(p.glob("*.json")) for p in sorted(root.iterdir()) if p.is_dir()} if root.is_dir() else {}
    subs = {name: files for name, files in subs.items() if files}
    if not subs:
        raise DetectionsError(f"--reference {folder}: no camera sub-folders of OpenPose *.json files; pass the "
                              "folder that holds one sub-folder per camera (cam01_json, ...)")
    mapping = match_cameras(list(subs), list(cameras))
    reference = {}
    for source, camera in mapping.items():
        frames = {}
        for path in subs[source]:
            number = _FRAME_NUMBER.search(path.stem)
            if number is None:
                raise DetectionsError(f"{path}: no frame number at the end of the file name (cam01.0000.json)")
            frames[int(number.group(1))] = without_missing_markers(_openpose_file(path, layout))
        reference[camera] = frames
    return reference


def in_video_pixels(reference: Dict[str, Dict[int, np.ndarray]], size: Tuple[int, int],
                    video_sizes: Dict[str, Tuple[int, int]]) -> Dict[str, Dict[int, np.ndarray]]:
    """The reference's keypoints, made on images of `size` (width, height), moved into each camera's video
    pixels where its video is a re-encode to another size (`calibration.frame_fit`); confidences kept."""
    return {name: {k: np.concatenate([fitted_pixels(keypoints[..., :2], size, video_sizes[name]),
                                      keypoints[..., 2:]], axis=-1) for k, keypoints in by_frame.items()}
            for name, by_frame in reference.items()}


def without_missing_markers(keypoints: np.ndarray) -> np.ndarray:
    """OpenPose keypoints (P, 17, 3) with confidence 0 where a coordinate is exactly 0: OpenPose's marker of a
    missing joint, which its JSON sometimes carries with a confidence (the Pose2Sim demo's cam01 nose in 6
    frames at x = 0, confidence 0.65: each would count as a 500 px error of whatever is scored against it)."""
    keypoints = np.array(keypoints, dtype=np.float64)
    keypoints[..., 2] = np.where((keypoints[..., :2] == 0.0).any(axis=-1), 0.0, keypoints[..., 2])
    return keypoints


def _present(keypoints: np.ndarray, min_conf: float) -> Tuple[np.ndarray, np.ndarray]:
    """(P, 17, 3) u, v, confidence -> u, v (P, 17, 2) with NaN below `min_conf`, and that mask (P, 17)."""
    keypoints = np.asarray(keypoints, dtype=np.float64).reshape(-1, NUM_JOINTS, 3)
    present = keypoints[..., 2] >= min_conf
    return np.where(present[..., None], keypoints[..., :2], np.nan), present


def score_view(estimated: np.ndarray, reference: np.ndarray, min_conf: float,
               match_px: float = MATCH_PX) -> Tuple[np.ndarray, np.ndarray]:
    """Errors (P, 17) of estimated persons' pixels (M, 17, 2), NaN where absent, against the reference persons
    (P, 17, 3) of the same view and frame (NaN where a reference person has no match or lacks the joint), and
    the mask (P, 17) of reference joints that count."""
    uv, present = _present(reference, min_conf)
    errors = np.full(present.shape, np.nan)
    for g, m in match_persons(np.asarray(estimated, dtype=np.float64), uv, match_px):
        errors[g] = joint_errors(estimated[m], uv[g])
    return errors, present


def reprojection_scores(poses: Dict[int, np.ndarray], reference: Dict[str, Dict[int, np.ndarray]],
                        cameras: Dict[str, Camera], min_conf: float, frames: Iterable[int],
                        match_px: float = MATCH_PX) -> Scored:
    """Scores of 3D poses {frame: (M, 17, 3) m, NaN absent} projected into each reference view."""
    scored: Scored = {name: [] for name in reference}
    wanted = list(frames)
    for name, by_frame in reference.items():
        camera = cameras[name]
        for k in wanted:
            if k not in by_frame:
                continue
            joints = poses.get(k, np.zeros((0, NUM_JOINTS, 3)))
            pixels = camera.project(joints)
            pixels[~camera.in_front(joints)] = np.nan
            scored[name].append(score_view(pixels, by_frame[k], min_conf, match_px))
    return scored


def reference_recording(reference: Dict[str, Dict[int, np.ndarray]], frames: Iterable[int]) -> Recording:
    """The reference's own 2D as recorded detections (`replay.replay` input) of `frames`: the backend on them
    gives the floor of the evaluation, what triangulating the reference itself reprojects to."""
    return Recording([{name: persons_from_keypoints(by_frame.get(k, np.zeros((0, NUM_JOINTS, 3))))
                       for name, by_frame in reference.items()} for k in frames], {n: n for n in reference})


class SensorDetections:
    """The sensors' 2D of a replay, kept step by step (`add` is `video_replay.run`'s per-step hook):
    {camera: {frame: (P, 17, 2) px, NaN absent}}."""

    def __init__(self) -> None:
        self.frames: Dict[str, Dict[int, np.ndarray]] = {}

    def add(self, step) -> None:
        for name, frame in step.frames.items():
            persons = frame.persons
            self.frames.setdefault(name, {})[step.index] = np.where(persons.conf[..., None] > 0, persons.joints,
                                                                    np.nan)


def detection_scores(detections: Dict[str, Dict[int, np.ndarray]], reference: Dict[str, Dict[int, np.ndarray]],
                     min_conf: float, match_px: float = MATCH_PX) -> Scored:
    """Scores of the sensors' 2D {camera: {frame: (P, 17, 2)}} against the reference, on the frames both have."""
    return {name: [score_view(pixels, reference[name][k], min_conf, match_px)
                   for k, pixels in sorted(by_frame.items()) if k in reference.get(name, {})]
            for name, by_frame in detections.items() if name in reference}


def _stats(errors: np.ndarray, present: np.ndarray) -> Dict[str, float]:
    """Mean and median of the scored errors, their count and the share of reference joints they cover."""
    scored = present & np.isfinite(errors)
    values = errors[scored]
    return {"mean_px": float(values.mean()) if values.size else float("nan"),
            "median_px": float(np.median(values)) if values.size else float("nan"),
            "joints": int(values.size), "coverage": float(values.size / max(int(present.sum()), 1))}


def summary(scored: Scored) -> Dict[str, object]:
    """All views together, per joint class (all views) and per view."""
    rows = [row for rows in scored.values() for row in rows]
    empty = np.zeros((0, NUM_JOINTS))
    errors = np.concatenate([e for e, _ in rows]) if rows else empty
    present = np.concatenate([p for _, p in rows]) if rows else empty.astype(bool)
    report = _stats(errors, present)
    report["by_class"] = {name: _stats(errors[:, list(joints)], present[:, list(joints)])
                          for name, joints in CLASSES.items()}
    report["defined_alike"] = _stats(errors[:, list(DEFINED_ALIKE)], present[:, list(DEFINED_ALIKE)])
    report["by_view"] = {name: _stats(np.concatenate([e for e, _ in view]) if view else empty,
                                      np.concatenate([p for _, p in view]) if view else empty.astype(bool))
                         for name, view in scored.items()}
    return report


def run_report(path: str, sensed: SensorDetections, reference: Dict[str, Dict[int, np.ndarray]],
               cameras: Dict[str, Camera], min_conf: float, replayed) -> Tuple[Dict[str, object], Scored]:
    """The report of one replay (`video_replay.ReplaySummary` `replayed`, its JSON lines at `path`, the
    sensors' 2D `sensed`): the 3D reprojection summary with "sensor_2d" and "replay" beside it, and its scores."""
    scored = reprojection_scores(read_poses_jsonl(path), reference, cameras, min_conf, range(replayed.frames))
    report = summary(scored)
    report["sensor_2d"] = summary(detection_scores(sensed.frames, reference, min_conf))
    report["replay"] = replayed.as_dict()
    return report, scored


def on_common_joints(runs: Dict[str, Scored]) -> Dict[str, Dict[str, float]]:
    """Each run's mean and median on only the reference joints every run scored (scores of the same reference
    frames, as `reprojection_scores` gives them): runs compared like for like, whatever each one missed."""
    flat = {label: [np.concatenate([e for e, _ in rows]) for rows in scored.values() if rows]
            for label, scored in runs.items()}
    errors = {label: np.concatenate(parts) if parts else np.zeros((0, NUM_JOINTS)) for label, parts in flat.items()}
    common = np.logical_and.reduce([np.isfinite(e) for e in errors.values()])
    return {label: _stats(e, common) for label, e in errors.items()}


def format_reports(results: Dict[str, Dict[str, object]]) -> str:
    """A few lines per run ("feedback", "no_feedback"): 3D reprojection and sensor 2D, classes, the verdict."""
    lines = []
    for label, report in results.items():
        if "replay" not in report:
            continue
        sensed = report["sensor_2d"]
        lines.append(f"{label}: 3D reprojection mean {report['mean_px']:.1f} px, median {report['median_px']:.1f} px "
                     f"({report['joints']} joints, coverage {100 * report['coverage']:.1f} %); sensors' 2D mean "
                     f"{sensed['mean_px']:.1f}, median {sensed['median_px']:.1f} px "
                     f"(coverage {100 * sensed['coverage']:.1f} %); {report['replay']['frames']} frames in "
                     f"{report['replay']['seconds']:.0f} s")
        alike = report["defined_alike"]
        lines.append(f"  limbs only (shoulders to ankles without hips, defined alike by both nets): 3D mean "
                     f"{alike['mean_px']:.1f}, median {alike['median_px']:.1f} px")
        lines.append("  by class (3D mean / median px): " + ", ".join(
            f"{name} {c['mean_px']:.1f} / {c['median_px']:.1f}" for name, c in report["by_class"].items()))
        lines.append("  by view (3D mean / median px): " + ", ".join(
            f"{name} {c['mean_px']:.1f} / {c['median_px']:.1f}" for name, c in report["by_view"].items()))
    if "reference_floor" in results:
        floor = results["reference_floor"]
        lines.append(f"floor: the backend on the reference's own 2D reprojects mean {floor['mean_px']:.1f} px, "
                     f"median {floor['median_px']:.1f} px (coverage {100 * floor['coverage']:.1f} %)")
    if "common" in results:
        lines.append("on the joints both runs have: " + ", ".join(
            f"{label} mean {c['mean_px']:.1f} / median {c['median_px']:.1f} px" for label, c in results["common"].items())
            + f" ({next(iter(results['common'].values()))['joints']} joints)")
    if {"feedback", "no_feedback"} <= set(results):
        on, off = results["feedback"]["mean_px"], results["no_feedback"]["mean_px"]
        lines.append(f"feedback on {on:.2f} px vs off {off:.2f} px mean: "
                     f"{'feedback helps' if on < off else 'feedback does not help'}")
    return "\n".join(lines)


def reference_floor(path: str, cameras: Sequence[Camera], backend_config: Dict[str, object],
                    reference: Dict[str, Dict[int, np.ndarray]], min_conf: float, frames: int,
                    fps: float) -> Dict[str, object]:
    """The backend (feedback off) on the reference's own 2D of `frames` frames, written to `path` and scored
    like a replay: the evaluation's floor."""
    pipeline = pipeline_from_config(cameras, backend_config, feedback=False, default_delay_s=1.0 / fps)
    writer = JsonlWriter(path)
    try:
        for k, result in replay(reference_recording(reference, range(frames)), pipeline, fps=fps, feedback=False):
            writer.write(result.skeletons, frame=k, t=k / fps)
    finally:
        writer.close()
    return summary(reprojection_scores(read_poses_jsonl(path), reference, {c.name: c for c in cameras}, min_conf,
                                       range(frames)))
