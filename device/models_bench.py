"""Speed of the fetched models on this machine's runtime, for `edgepose bench device`.

Runs the sensor's inference loop on a real video: the detector every `detector_every` frames (once a second at
30 fps, as the sensor does) and the pose net on each detected person (at most `max_persons`) every frame,
with the crop warp (turned by the detection's angle) and heatmap post-processing of `device/crops.py` and
`device/heatmaps.py`.
"""
import os
import time
from typing import Dict

import cv2
import numpy as np

from . import crops as cropping
from .detector import Detector
from .heatmaps import postprocess
from .model_spec import load_model_spec
from .posenet import PoseNet
from .runtime import ModelError, ModelFiles, open_model


def _median_ms(times):
    return float(np.median(times) * 1e3) if times else None


def bench_models(models_dir: str, video: str, frames: int = 90, start_frame: int = 500, device: str = "cpu",
                 detector_every: int = 30, max_persons: int = 3) -> Dict[str, object]:
    """Median detector and per-crop pose milliseconds, and the loop's frames per second, on `video` from
    `start_frame` (vtest.avi's pedestrians come close to the camera from frame 500 on)."""
    def path(name):
        return os.path.join(models_dir, name)

    detector = Detector(open_model(ModelFiles(path("pose_detection.tflite")), device),
                        load_model_spec(path("pose_detection.spec.yaml")), score_threshold=0.5, nms_iou=0.3)
    posenet = PoseNet(open_model(ModelFiles(path("pose_landmark_full.tflite")), device),
                      load_model_spec(path("pose_landmark_full.spec.yaml")))
    capture = cv2.VideoCapture(video)
    if not capture.isOpened():
        raise ModelError("cannot open the benchmark video %s: run tools/fetch-test-media.sh" % video)
    capture.set(cv2.CAP_PROP_POS_FRAMES, start_frame)
    in_h, in_w = posenet.input_hw
    quant = cropping.Quantisation(*posenet.input_quant) if posenet.input_quant else None
    detect_s, pose_s, boxes, angles, done = [], [], np.zeros((0, 4)), np.zeros(0), 0
    start = time.perf_counter()
    while done < frames:
        ok, frame = capture.read()
        if not ok:
            break
        if done % detector_every == 0 or not len(boxes):
            t = time.perf_counter()
            found = detector.detect(frame)
            detect_s.append(time.perf_counter() - t)
            boxes = cropping.crop_boxes(found.boxes[:max_persons], aspect=in_w / float(in_h))
            angles = found.angles[:max_persons]
        for box, angle in zip(boxes, angles):
            t = time.perf_counter()
            tensor, _ = cropping.preprocess(frame, box, posenet.input_hw, quant=quant,
                                            pixel_range=posenet.pixel_range, rgb=posenet.rgb, angle=angle)
            maps = posenet.run(tensor)
            postprocess(np.ascontiguousarray(maps.transpose(0, 3, 1, 2)),
                        cropping.heatmap_affine(box[None], (in_w, in_h), posenet.input_from_heatmap,
                                                np.array([angle])))
            pose_s.append(time.perf_counter() - t)
        done += 1
    elapsed = time.perf_counter() - start
    capture.release()
    return {
        "backend": {"detector": detector.model.backend, "pose": posenet.model.backend},
        "frames": done, "detect_ms": _median_ms(detect_s), "pose_per_crop_ms": _median_ms(pose_s),
        "crops_per_frame": len(pose_s) / float(max(done, 1)), "fps": done / elapsed if elapsed > 0 else 0.0,
        "detector_every": detector_every, "start_frame": start_frame,
    }
