"""The int8 models for the tests, built by the real quantiser on a small real calibration set, once per
content into .cache/int8-test/KEY (the key hashes the float models, the quantisation code and the
calibration set, so a change to any of them builds anew and a clean checkout builds once).

`edgepose models quantize` calibrates on 24 frames per media file (about 70 s of quantising at load 9); the
tests take CALIBRATION_FRAMES per file of vtest.avi and the Pose2Sim videos (about 25 s): the same ops,
quantised the same way, with ranges from fewer frames.
"""
import glob
import hashlib
import os
import re
import shutil
import tempfile

import helpers_device_media as media
import pytest

CALIBRATION_FRAMES = 2
CACHE = os.path.join(media.ROOT, ".cache", "int8-test")
POSE2SIM_VIDEOS = os.path.join(media.ROOT, ".cache", "pose2sim", "videos")
FLOAT_FILES = ("pose_detection.tflite", "pose_detection.spec.yaml", "pose_landmark_full.tflite",
               "pose_landmark_full.spec.yaml")
CODE = ("quantize.py", "edgetpu_rewrite.py", "detector.py", "crops.py", "posenet.py")


def calibration_media():
    """vtest.avi and the Pose2Sim videos, or skip with the commands that fetch them."""
    videos = sorted(glob.glob(os.path.join(POSE2SIM_VIDEOS, "*.mp4")))
    if not videos:
        pytest.skip("the Pose2Sim demo is not fetched: run tools/fetch-pose2sim-demo.sh")
    return [media.media("vtest.avi")] + videos


def _key(models, paths):
    digest = hashlib.sha256(("frames=%d" % CALIBRATION_FRAMES).encode())
    code = os.path.join(media.ROOT, "device")
    for path in [os.path.join(models, name) for name in FLOAT_FILES] + [os.path.join(code, n) for n in CODE]:
        with open(path, "rb") as f:
            digest.update(f.read())
    digest.update("\n".join(os.path.relpath(p, media.ROOT) for p in paths).encode())
    return digest.hexdigest()[:16]


def built_int8_models():
    """The folder holding the float and int8 models and specs (built now unless the cache has them), or skip
    with the install or fetch command that is missing."""
    pytest.importorskip("ai_edge_quantizer", reason="pip install -e '.[quantize]' (ai-edge-quantizer)")
    from edgepose.device.quantize import calibration_frames, quantize_models

    models, paths = media.models_dir(), calibration_media()
    target = os.path.join(CACHE, _key(models, paths))
    if os.path.isfile(os.path.join(target, "pose_detection_int8.spec.yaml")):
        return target
    os.makedirs(CACHE, exist_ok=True)
    building = tempfile.mkdtemp(prefix="building-", dir=CACHE)
    try:
        for name in FLOAT_FILES:
            shutil.copy2(os.path.join(models, name), building)
        quantize_models(building, lambda: calibration_frames(paths, CALIBRATION_FRAMES))
        os.replace(building, target)  # whole or not at all; a concurrent build that won leaves its copy
        for stale in os.listdir(CACHE):  # the models of earlier code or media
            if re.fullmatch("[0-9a-f]{16}", stale) and stale != os.path.basename(target):
                shutil.rmtree(os.path.join(CACHE, stale), ignore_errors=True)
    except OSError:
        if not os.path.isdir(target):
            raise
    finally:
        shutil.rmtree(building, ignore_errors=True)
    return target
