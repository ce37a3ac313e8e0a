"""crop.redetect_min_interval_s bounds the detections degenerate crops ask for: the real pipeline built from a
real YAML config with the real models on a real video whose crops degenerate on every frame (crop.redetect_conf
above any mean confidence), stamped 25 frames per second."""
import functools

import cv2
import helpers_devapp as devapp
import helpers_device_media as media
import pytest
import yaml
from edgepose.device import app
from edgepose.proto.config import ConfigError, load_sensor_config

FRAMES = 30
FRAME_NS = 40_000_000   # 25 fps


@functools.lru_cache(maxsize=1)
def real_frames():
    """FRAMES frames of vtest.avi from where its near pedestrians walk through."""
    capture = cv2.VideoCapture(media.media("vtest.avi"))
    try:
        capture.set(cv2.CAP_PROP_POS_FRAMES, devapp.VTEST_FIRST_FRAME)
        frames = [capture.read()[1] for _ in range(FRAMES)]
    finally:
        capture.release()
    assert all(frame is not None for frame in frames)
    return tuple(frames)


def run(tmp_path, interval_s):
    """Per frame whether a degenerate crop was asking for a detection before it and whether the detector ran,
    with the capture times (ns)."""
    path = tmp_path / ("sensor_%s.yaml" % interval_s)
    path.write_text(yaml.safe_dump({
        "models": devapp.models_config(), "security": {"mode": "plain"}, "detector": {"period_s": 10.0},
        "crop": {"redetect_conf": 0.99, "redetect_min_interval_s": interval_s}}))
    config = load_sensor_config(str(path))
    detector, pose, models_id = app.model_stages(config["models"], "cpu")()
    pipeline = app.pipeline_factory(config)(detector, pose, models_id)
    frames = []
    for index, image in enumerate(real_frames()):
        asking, before = pipeline.tracker.redetect, pipeline.detections
        pipeline.process(image, index * FRAME_NS)
        frames.append((index * FRAME_NS, asking, pipeline.detections > before))
    return frames


def test_degenerate_crops_redetect_at_most_once_per_interval(tmp_path):
    unbounded = run(tmp_path, 0.0)
    asked = [detected for _, asking, detected in unbounded if asking]
    assert len(asked) >= FRAMES // 2 and all(asked)  # no bound: every request answered on the next frame
    bounded = run(tmp_path, 0.5)
    times = [stamp for stamp, _, detected in bounded if detected]
    granted = [stamp for stamp, asking, detected in bounded if asking and detected]
    refused = [stamp for stamp, asking, detected in bounded if asking and not detected]
    last = {later: earlier for earlier, later in zip(times, times[1:])}
    assert len(granted) >= 1 and len(refused) >= FRAMES // 2
    assert all(stamp - last[stamp] >= 500_000_000 for stamp in granted)
    # A refused request is answered on the first frame 0.5 s after the detection before it.
    assert all(any(0 <= stamp - earlier < 500_000_000 for earlier in times) for stamp in refused)
    assert len(times) < len([1 for _, _, detected in unbounded if detected]) // 2


def test_redetect_min_interval_is_validated(tmp_path):
    path = tmp_path / "sensor.yaml"
    path.write_text(yaml.safe_dump({"crop": {"redetect_min_interval_s": -0.1}}))
    with pytest.raises(ConfigError, match=r"crop\.redetect_min_interval_s.*-0\.1"):
        load_sensor_config(str(path))
