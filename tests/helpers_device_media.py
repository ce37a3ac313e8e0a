"""Paths of the downloaded real models and media, and the skip that names the command fetching them."""
import os

import cv2
import pytest
from edgepose.device.models_fetch import default_models_dir
from edgepose.device.runtime import ModelError, cpu_interpreter_class

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
MEDIA_DIR = os.environ.get("EDGEPOSE_MEDIA", os.path.join(ROOT, ".cache", "media"))


def models_dir(interpreter=True):
    """The fetched models' folder, or skip with the command that fetches them (or when no interpreter is here
    to run them, unless `interpreter` is False)."""
    directory = default_models_dir()
    needed = ["pose_detection.tflite", "pose_detection.spec.yaml", "pose_landmark_full.tflite", "pose_landmark_full.spec.yaml"]
    missing = [n for n in needed if not os.path.isfile(os.path.join(directory, n))]
    try:
        if interpreter:
            cpu_interpreter_class()
    except ModelError as exc:
        pytest.skip(str(exc))
    if missing:
        pytest.skip("real models not fetched (%s missing in %s): run `edgepose models fetch`"
                    % (", ".join(missing), directory))
    return directory


def media(name):
    """Path of a test media file, or skip with the command that downloads it."""
    path = os.path.join(MEDIA_DIR, name)
    if not os.path.isfile(path):
        pytest.skip("test media %s not downloaded: run `tools/fetch-test-media.sh`" % path)
    return path


def video_frame(path, index):
    capture = cv2.VideoCapture(path)
    try:
        capture.set(cv2.CAP_PROP_POS_FRAMES, index)
        ok, frame = capture.read()
    finally:
        capture.release()
    assert ok, "cannot read frame %d of %s" % (index, path)
    return frame
