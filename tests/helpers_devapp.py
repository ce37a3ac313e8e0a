"""Test media the device-app tests write themselves: a small video and a folder of images."""
import os
import socket

import cv2
import numpy as np
import pytest


def frame_image(index: int, width: int = 160, height: int = 120) -> np.ndarray:
    """A BGR image whose grey level right of the label encodes `index` (survives lossy video coding)."""
    image = np.full((height, width, 3), (index * 8) % 256, np.uint8)
    cv2.putText(image, str(index % 100), (2, height - 10), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (255, 255, 255), 1)
    return image


def level(image: np.ndarray) -> int:
    """The index-encoding grey level of an image written by `frame_image` (0..255)."""
    return int(round(float(image[:, 60:].mean())))


def write_video(path: str, frames: int, fps: float = 30.0, width: int = 160, height: int = 120) -> str:
    """Write an MJPG AVI of `frames` frames; returns the path."""
    writer = cv2.VideoWriter(path, cv2.VideoWriter_fourcc(*"MJPG"), fps, (width, height))
    assert writer.isOpened(), "OpenCV cannot write MJPG AVI here"
    for index in range(frames):
        writer.write(frame_image(index, width, height))
    writer.release()
    return path


def write_images(folder: str, frames: int, width: int = 160, height: int = 120) -> str:
    """Write `frames` PNGs named so that name order is frame order; returns the folder."""
    os.makedirs(folder, exist_ok=True)
    for index in range(frames):
        cv2.imwrite(os.path.join(folder, f"img_{index:04d}.png"), frame_image(index, width, height))
    return folder


ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
MEDIA_DIR = os.environ.get("EDGEPOSE_MEDIA", os.path.join(ROOT, ".cache", "media"))
# vtest.avi's near pedestrians walk through from about frame 520 on.
VTEST_FIRST_FRAME = 520


def models_config():
    """The `models:` section for the fetched real models, or skip naming the command that fetches them."""
    from edgepose.device.models_fetch import default_models_dir
    from edgepose.device.runtime import ModelError, cpu_interpreter_class
    try:
        cpu_interpreter_class()
    except ModelError as exc:
        pytest.skip(f"no TFLite interpreter here: {exc}")
    folder = default_models_dir()
    files = {"detector": "pose_detection", "pose": "pose_landmark_full"}
    config = {role: {"spec": os.path.join(folder, name + ".spec.yaml"), "cpu": os.path.join(folder, name + ".tflite"),
                     "edgetpu": None} for role, name in files.items()}
    missing = [p for entry in config.values() for p in (entry["spec"], entry["cpu"]) if not os.path.isfile(p)]
    if missing:
        pytest.skip(f"real models not fetched ({', '.join(missing)}): run `edgepose models fetch`")
    return config


def vtest_clip(path: str, frames: int) -> str:
    """Write `frames` real frames of Debian opencv-doc's vtest.avi (from VTEST_FIRST_FRAME, 10 fps) to an
    MJPG AVI, or skip naming the command that downloads vtest.avi."""
    source = os.path.join(MEDIA_DIR, "vtest.avi")
    if not os.path.isfile(source):
        pytest.skip(f"test media {source} not downloaded: run `tools/fetch-test-media.sh`")
    capture = cv2.VideoCapture(source)
    capture.set(cv2.CAP_PROP_POS_FRAMES, VTEST_FIRST_FRAME)
    writer = cv2.VideoWriter(path, cv2.VideoWriter_fourcc(*"MJPG"), capture.get(cv2.CAP_PROP_FPS), (768, 576))
    for _ in range(frames):
        ok, image = capture.read()
        assert ok, f"{source} ends before frame {VTEST_FIRST_FRAME + frames}"
        writer.write(image)
    writer.release()
    capture.release()
    return path


def free_port() -> int:
    """A loopback TCP port nobody listens on. A plain socket, closed at once: a ZeroMQ probe closes in its
    I/O thread later, and a peer connecting meanwhile would find it still listening. Under pytest-xdist
    (tools/test.sh) each worker takes only its own share of the ports, so that two workers never hand out the
    same port between the probe and the bind (the kernel gives bind() odd ports only: shared by port // 2)."""
    workers = int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1"))
    worker = int(os.environ.get("PYTEST_XDIST_WORKER", "gw0")[2:])
    while True:
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as probe:
            probe.bind(("127.0.0.1", 0))
            port = probe.getsockname()[1]
        if port // 2 % workers == worker:
            return port
