"""2D error of the sensor's joints against the Pose2Sim demo's OpenPose reference, for sensor variants.

The real fetched models on the four portrait cameras of `.cache/pose2sim` (tools/fetch-pose2sim-demo.sh), 100
frames each, through `SensorPipeline` without feedback; per frame the person with the largest confidence sum
against the reference person with the most confident joints (OpenPose BODY_25B, whose first 17 joints are
COCO-17), moved into the pixels of cam01 and cam02, whose videos are re-encodes of the 1088 x 1920 images
the reference was made on (`calibration.fitted_pixels`). Joints confident in both (> 0.3). Variants: the
heatmap convention of the fetched spec or the old cell-centre default (`heatmap.offset_px` left out), crops
turned or not (`crop.rotate`), the detector once a second or every frame.

    python tools/sensor_2d_error.py [--root .cache/pose2sim] [--models models]
"""
import argparse
import json
import os

import cv2
import numpy as np
from edgepose.device import models_fetch
from edgepose.device.crop_tracker import CropTracker
from edgepose.device.detector import Detector
from edgepose.device.model_spec import load_model_spec, parse_model_spec
from edgepose.device.pipeline import CropPoseStage, SensorPipeline
from edgepose.device.posenet import PoseNet
from edgepose.device.runtime import ModelFiles, open_model
from edgepose.proto.calibration import fitted_pixels

FRAMES, FPS, CAMERAS = 100, 60, ("cam01", "cam02", "cam03", "cam04")
REFERENCE_SIZE = (1088, 1920)  # width, height of the images the reference was made on
GROUPS = {"face": [0, 1, 2, 3, 4], "shoulders": [5, 6], "arms": [7, 8, 9, 10], "hips": [11, 12],
          "legs": [13, 14, 15, 16]}


def reference(root: str, camera: str, index: int) -> np.ndarray:
    """The OpenPose person (17, 3) x, y, confidence with the most confident COCO-17 joints of one frame."""
    path = os.path.join(root, "pose", camera + "_json", "%s.%04d.json" % (camera, index))
    with open(path) as handle:
        people = json.load(handle)["people"]
    return max((np.reshape(p["pose_keypoints_2d"], (-1, 3))[:17] for p in people), key=lambda a: a[:, 2].sum())


def errors(root: str, detector: Detector, stage: CropPoseStage, rotate: bool, period_s: float) -> np.ndarray:
    """Per joint of every frame its error in px (NaN where not confident in both), (frames, 17)."""
    rows = []
    for camera in CAMERAS:
        tracker = CropTracker(period_s=period_s, aspect=stage.aspect, rotate=rotate)
        pipeline = SensorPipeline(camera, detector, stage, tracker, feedback=None)
        capture = cv2.VideoCapture(os.path.join(root, "videos", camera + ".mp4"))
        size = (int(capture.get(cv2.CAP_PROP_FRAME_WIDTH)), int(capture.get(cv2.CAP_PROP_FRAME_HEIGHT)))
        for index in range(FRAMES):
            ok, frame = capture.read()
            if not ok:
                break
            truth = reference(root, camera, index)
            truth_px = fitted_pixels(truth[:, :2], REFERENCE_SIZE, size)
            persons = pipeline.process(frame, int(index * 1e9 / FPS))[0].persons
            row = np.full(17, np.nan)
            if len(persons.conf):
                best = int(np.argmax(persons.conf.sum(axis=1)))
                seen = (persons.conf[best] > 0.3) & (truth[:, 2] > 0.3)
                row[seen] = np.linalg.norm(persons.joints[best] - truth_px, axis=1)[seen]
            rows.append(row)
        capture.release()
    return np.array(rows)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--root", default=os.path.join(".cache", "pose2sim"))
    parser.add_argument("--models", default=models_fetch.default_models_dir())
    args = parser.parse_args()
    models = args.models
    detector = Detector(open_model(ModelFiles(os.path.join(models, "pose_detection.tflite")), "cpu"),
                        load_model_spec(os.path.join(models, "pose_detection.spec.yaml")))
    cell_centre = dict(models_fetch.POSE_SPEC, heatmap={k: v for k, v in models_fetch.POSE_SPEC["heatmap"].items()
                                                        if k not in ("stride", "offset_px")})
    stages = {name: CropPoseStage(PoseNet(open_model(ModelFiles(os.path.join(models, "pose_landmark_full.tflite")),
                                                     "cpu"), parse_model_spec(spec)))
              for name, spec in (("cell centre", cell_centre), ("spec", models_fetch.POSE_SPEC))}
    for convention, rotate, period_s in (("cell centre", False, 1.0), ("spec", False, 1.0), ("spec", True, 1.0),
                                         ("cell centre", False, 1e-9), ("spec", False, 1e-9), ("spec", True, 1e-9)):
        table = errors(args.root, detector, stages[convention], rotate, period_s)
        found = table[np.isfinite(table)]
        groups = " ".join("%s %.1f" % (g, np.nanmedian(table[:, idx])) for g, idx in GROUPS.items())
        print("%-11s rotate %-5s detector %-11s joints %5d  median %5.1f  mean %6.1f px | median %s" % (
            convention, rotate, "every frame" if period_s < 1e-3 else "1 s", len(found), np.median(found),
            found.mean(), groups))


if __name__ == "__main__":
    main()
