"""A simulated recording on disk, in the formats a user's real one comes in.

    DIR/calibration.toml                                   the rig (proto.calibration TOML, metres)
    DIR/pose/<camera>_json/<camera>_000000000123_keypoints.json   OpenPose JSON, COCO-17 keypoints (layout coco17)
    DIR/gt.npz                                             the ground truth (sim.scene.Scene.save)
    DIR/sim.json                                           how it was made: rig, seed, scene and error model

so that ``edgepose replay --calibration DIR/calibration.toml --openpose DIR/pose --layout coco17`` and
``edgepose eval --sim-gt DIR/gt.npz`` run on it as on a real recording.
"""
import json
import os
from typing import List, Sequence

import numpy as np
from edgepose.proto.calibration import save_calibration

from .detection_model import CameraDetections
from .scene import Scene

LAYOUT = "coco17"


def frame_file(folder: str, camera: str, frame: int) -> str:
    """OpenPose's file name of `frame` of `camera` inside `folder`."""
    return os.path.join(folder, f"{camera}_{frame:012d}_keypoints.json")


def openpose_json(keypoints: np.ndarray) -> str:
    """OpenPose JSON of the persons of one frame, keypoints (n, 17, 3), pixels to 1/1000 px."""
    people = [{"person_id": [-1], "pose_keypoints_2d": [round(float(v), 3) for v in person.ravel()]}
              for person in keypoints]
    return json.dumps({"version": 1.3, "people": people}, separators=(",", ":"))


def write_recording(out: str, cameras: Sequence, scene: Scene, detections: List[CameraDetections],
                    info: dict) -> List[str]:
    """Write the recording of `detections` (one per camera, in the order of `cameras`) into folder `out`;
    returns the paths of the calibration, the pose folder and the ground truth."""
    if len(detections) != len(cameras):
        raise ValueError(f"{len(detections)} cameras of detections for a rig of {len(cameras)}: give one each")
    pose = os.path.join(out, "pose")
    os.makedirs(pose, exist_ok=True)
    calibration = os.path.join(out, "calibration.toml")
    save_calibration(calibration, list(cameras))
    for camera, dets in zip(cameras, detections):
        folder = os.path.join(pose, f"{camera.name}_json")
        os.makedirs(folder, exist_ok=True)
        for t in range(len(dets.keypoints)):
            with open(frame_file(folder, camera.name, t), "w") as f:
                f.write(openpose_json(dets.frame(t)))
    truth = os.path.join(out, "gt.npz")
    scene.save(truth)
    with open(os.path.join(out, "sim.json"), "w") as f:
        json.dump(info, f, indent=1)
    return [calibration, pose, truth]
