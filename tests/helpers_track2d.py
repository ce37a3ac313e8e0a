"""One real sensor pipeline (the fetched BlazePose models on the CPU, the default config, no feedback) over
the frames of a real video at a chosen detector period, in media time; and its 2D error against an OpenPose
reference of the same frames (BODY_25B mapped onto COCO-17 by `edgepose.proto.joints`)."""
import glob
import json
import os
from typing import Dict, List, Optional

import cv2
import numpy as np
import pytest
from edgepose.device import app
from edgepose.proto import joints as joint_sets
from edgepose.proto.config_schema import defaults
from edgepose.proto.config_sensor import SENSOR_SCHEMA
from helpers_devapp import ROOT, models_config

POSE2SIM = os.path.join(ROOT, ".cache", "pose2sim")
EVERY_FRAME_S = 1e-9  # a detector period shorter than any frame interval: the detector runs on every frame


def pose2sim_camera(name: str):
    """(video path, OpenPose JSON folder) of one Pose2Sim demo camera, or skip naming the fetch command."""
    video = os.path.join(POSE2SIM, "videos", name + ".mp4")
    folder = os.path.join(POSE2SIM, "pose", name + "_json")
    if not (os.path.isfile(video) and os.path.isdir(folder)):
        pytest.skip(f"Pose2Sim demo not fetched ({video}): run `tools/fetch-pose2sim-demo.sh`")
    return video, folder


def read_frames(path: str, first: int = 0, count: Optional[int] = None) -> List[np.ndarray]:
    capture = cv2.VideoCapture(path)
    capture.set(cv2.CAP_PROP_POS_FRAMES, first)
    frames = []
    while count is None or len(frames) < count:
        ok, image = capture.read()
        if not ok:
            break
        frames.append(image)
    capture.release()
    return frames


class Run:
    """Per frame the persons the pipeline sent, the crops it ran the net on and whether it detected."""

    def __init__(self):
        self.persons, self.detected = [], []


def run_pipeline(frames: List[np.ndarray], fps: float, period_s: float, stages=None,
                 crop: Optional[Dict[str, float]] = None, heatmap: Optional[Dict[str, float]] = None) -> Run:
    """The default sensor pipeline with detector.period_s = `period_s` (and `crop`, `heatmap` keys overridden) over
    `frames`, stamped in media time (frame k at k / fps s). `stages`: the real (detector, pose, id)."""
    config = defaults(SENSOR_SCHEMA)
    config["models"] = models_config()
    config["detector"]["period_s"] = period_s
    config["feedback"]["enabled"] = False
    config["crop"].update(crop or {})
    config["heatmap"].update(heatmap or {})
    stages = stages or app.model_stages(config["models"], "cpu")()
    pipeline = app.pipeline_factory(config)(*stages)
    run = Run()
    for index, image in enumerate(frames):
        before = pipeline.detections
        message, _ = pipeline.process(image, int(round(index * 1e9 / fps)))
        run.persons.append(message.persons)
        run.detected.append(pipeline.detections > before)
    return run


def openpose_reference(folder: str, count: int) -> List[np.ndarray]:
    """Per frame the OpenPose people as (P, 17, 3) x, y, confidence in COCO-17 order."""
    mapping = np.asarray(joint_sets.TO_COCO17["body25b"])
    out = []
    for path in sorted(glob.glob(os.path.join(folder, "*.json")))[:count]:
        with open(path) as handle:
            people = json.load(handle)["people"]
        rows = [np.asarray(p["pose_keypoints_2d"], dtype=np.float64).reshape(-1, 3)[mapping] for p in people]
        out.append(np.stack(rows) if rows else np.zeros((0, 17, 3)))
    return out


def errors_against(run: Run, reference: List[np.ndarray], min_ref_conf: float = 0.3) -> Dict[str, float]:
    """2D error px of the main person (OpenPose's person with the most confident joints, the sensor's person
    nearest to it) over joints the reference is confident in. A reference joint the sensor has not (absent,
    or no person) counts as missed, not as an error: `coverage` is the share of reference joints it had."""
    errors, wanted = [], 0
    for persons, people in zip(run.persons, reference):
        if len(people) == 0:
            continue
        person = people[np.argmax((people[..., 2] > min_ref_conf).sum(axis=1))]
        good = person[:, 2] > min_ref_conf
        wanted += int(good.sum())
        if len(persons.ids) == 0:
            continue
        distance = np.linalg.norm(persons.joints - person[None, :, :2], axis=-1)
        valid = (persons.conf > 0) & good[None]
        mean = np.where(valid, distance, 0).sum(1) / np.maximum(valid.sum(1), 1)
        best = int(np.argmin(np.where(valid.any(1), mean, np.inf)))
        errors.extend(distance[best][valid[best]].tolist())
    errors = np.asarray(errors)
    return {"median_px": float(np.median(errors)) if errors.size else float("nan"),
            "mean_px": float(errors.mean()) if errors.size else float("nan"),
            "coverage": errors.size / max(wanted, 1)}
