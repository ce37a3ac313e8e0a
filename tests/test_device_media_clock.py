"""Media-time playback of recordings: frames stamped start + media time, every frame in order, the same stamps
and indices on every run, the detector's period in media time, the source index on the wire."""
import json
import os
import subprocess
import sys
import textwrap
import time

import cv2
import numpy as np
import pytest
import zmq
from edgepose.device import sources
from edgepose.device.app import model_stages, pipeline_factory
from edgepose.device.zmq_context import ClosingContext
from edgepose.proto import topics, wire
from edgepose.proto.config import parse_sensor_config
from helpers_devapp import MEDIA_DIR, VTEST_FIRST_FRAME, level, models_config, write_images, write_video

START_NS = 1_700_000_000_123_456_789


def take_all(source, pause_every=0):
    """Every frame of a started source; with `pause_every` k the consumer dawdles on every k-th frame."""
    frames = []
    try:
        while not source.ended:
            frame = source.get(timeout=2.0)
            if frame is not None:
                frames.append(frame)
                if pause_every and frame.index % pause_every == 0:
                    time.sleep(0.02)
    finally:
        source.stop()
    return frames


def test_two_files_on_the_media_clock_give_the_same_stamps_and_indices_on_every_run(tmp_path):
    first = write_video(str(tmp_path / "cam01.avi"), frames=30, fps=60.0)
    second = write_video(str(tmp_path / "cam02.avi"), frames=24, fps=60.0, width=192, height=144)
    runs = []
    for pause_every in (0, 3):   # a consumer that keeps up, and one that does not
        runs.append({path: [(f.index, f.capture_ns, level(f.image)) for f in take_all(
            sources.open_source(path, media_start_ns=START_NS), pause_every)] for path in (first, second)})
    assert runs[0] == runs[1]
    for path, count in ((first, 30), (second, 24)):
        frames = runs[0][path]
        assert [index for index, _, _ in frames] == list(range(count))       # every frame, in order
        assert [stamp for _, stamp, _ in frames] == [START_NS + round(k * 1e9 / 60) for k in range(count)]
        assert all(abs(grey - 8 * index) <= 4 for index, _, grey in frames)  # each its own frame's image
    # The same media instant gets the same stamp in both files, whatever each process's speed.
    assert [s for _, s, _ in runs[0][first][:24]] == [s for _, s, _ in runs[0][second]]


def test_an_image_folder_on_the_media_clock_counts_frames_at_camera_fps(tmp_path):
    folder = write_images(str(tmp_path / "imgs"), frames=5)
    frames = take_all(sources.open_source(folder, fps=25, media_start_ns=START_NS))
    assert [(f.index, f.capture_ns) for f in frames] == [(k, START_NS + k * 40_000_000) for k in range(5)]


def test_media_clock_counts_frames_where_the_container_time_stops_rising():
    clock = sources.MediaClock(START_NS, 50.0, "video x")
    stamps = [clock.stamp(0, 0.0), clock.stamp(1, 20.0), clock.stamp(2, 20.0), clock.stamp(3, 999.0)]
    assert [s - START_NS for s in stamps] == [0, 20_000_000, 40_000_000, 60_000_000]


@pytest.mark.parametrize("start, fps, message", [
    (0, 30.0, "positive integer"), (-5, 30.0, "positive integer"), (1.5e18, 30.0, "positive integer"),
    (START_NS, 0.0, "positive fps"),
])
def test_media_clock_refuses_bad_start_or_rate(start, fps, message):
    with pytest.raises(sources.SourceError, match=message):
        sources.MediaClock(start, fps, "video x")


def test_a_camera_has_no_media_time():
    with pytest.raises(sources.SourceError, match="a camera has no media time"):
        sources.open_source("/dev/video99", media_start_ns=START_NS)


def test_device_run_refuses_start_ns_on_the_wall_clock(tmp_path):
    config = tmp_path / "sensor.yaml"
    config.write_text("security: {mode: plain}\n")
    done = subprocess.run([sys.executable, "-m", "edgepose.cli", "device", "run", "--config", str(config),
                           "--start-ns", "5"], capture_output=True, text=True, timeout=60)
    assert done.returncode == 2 and "--start-ns 5: only with --clock media" in done.stderr


def recorded_clip(path, frames, fps, mirror=False):
    """`frames` real frames of vtest.avi (people walking) written as an MJPG AVI at `fps`, optionally mirrored
    (a second view of other content); skips naming the command that downloads vtest.avi."""
    source = os.path.join(MEDIA_DIR, "vtest.avi")
    if not os.path.isfile(source):
        pytest.skip(f"test media {source} not downloaded: run `tools/fetch-test-media.sh`")
    capture = cv2.VideoCapture(source)
    capture.set(cv2.CAP_PROP_POS_FRAMES, VTEST_FIRST_FRAME)
    writer = cv2.VideoWriter(path, cv2.VideoWriter_fourcc(*"MJPG"), fps, (768, 576))
    for _ in range(frames):
        ok, image = capture.read()
        assert ok, f"{source} ends early"
        writer.write(cv2.flip(image, 1) if mirror else image)
    writer.release()
    capture.release()
    return path


def sensor_config(tmp_path, name, clip, frames_port):
    path = tmp_path / f"{name}.yaml"
    path.write_text(textwrap.dedent(f"""
        sensor: {{id: {name}}}
        camera: {{source: {clip}}}
        runtime: {{device: cpu}}
        models: {json.dumps(models_config())}
        sender: {{endpoint: "tcp://127.0.0.1:{frames_port}", sndhwm: 64, linger_ms: 500}}
        feedback: {{enabled: false}}
        security: {{mode: plain}}
    """))
    return str(path)


def test_two_sensors_playing_two_files_on_the_media_clock_send_the_same_frames_every_run(tmp_path):
    """Two `edgepose device run --clock media --start-ns T` processes, one per file, twice: every frame sent,
    stamped T + k / fps, carrying k as Frame2D.source_index, the same in both runs."""
    clips = {"cam_01": recorded_clip(str(tmp_path / "cam01.avi"), 6, 30.0),
             "cam_02": recorded_clip(str(tmp_path / "cam02.avi"), 6, 30.0, mirror=True)}
    runs = []
    for _ in range(2):
        context = ClosingContext()
        pull = context.socket(zmq.PULL)
        pull.setsockopt(zmq.MAXMSGSIZE, topics.MAX_MESSAGE_BYTES)
        port = pull.bind_to_random_port("tcp://127.0.0.1")
        sensors = [subprocess.Popen([sys.executable, "-m", "edgepose.cli", "device", "run", "--json", "--config",
                                     sensor_config(tmp_path, name, clip, port), "--clock", "media",
                                     "--start-ns", str(START_NS)], stdout=subprocess.PIPE,
                                    stderr=subprocess.PIPE, text=True) for name, clip in clips.items()]
        received = []
        deadline = time.monotonic() + 120
        while (any(s.poll() is None for s in sensors) or pull.poll(200)) and time.monotonic() < deadline:
            if pull.poll(100):
                received.append(wire.decode_frame2d(pull.recv()))
        counters = []
        for sensor in sensors:
            out, err = sensor.communicate(timeout=30)
            assert sensor.returncode == 0, err[-3000:]
            counters.append(json.loads(out.strip().splitlines()[-1]))
        context.close()
        assert [c["frames"] for c in counters] == [6, 6] and all(c["send_dropped"] == 0 for c in counters)
        runs.append(sorted((f.sensor_id, f.source_index, f.capture_ns, f.width) for f in received))
    expected = sorted((name, k, START_NS + round(k * 1e9 / 30), 768) for name in clips for k in range(6))
    assert runs[0] == expected and runs[1] == expected


def test_the_detector_period_is_media_time(tmp_path):
    """A 60 fps recording played far slower than real time by the real models: the detector runs when a
    detector period of media time has passed since its last run (or when nothing is tracked), never by the
    wall clock."""
    clip = recorded_clip(str(tmp_path / "clip.avi"), 16, 60.0)
    config = parse_sensor_config(json.dumps({"models": models_config(), "detector": {"period_s": 0.1},
                                             "runtime": {"device": "cpu"}}))
    detector, pose, models_id = model_stages(config["models"], "cpu")()
    pipeline = pipeline_factory(config)(detector, pose, models_id)
    ran, tracked, stamps = [], [], []
    for frame in take_all(sources.open_source(clip, media_start_ns=START_NS)):
        tracked.append(len(pipeline.tracker.crops.ids) > 0)
        before = pipeline.detections
        pipeline.process(frame.image, frame.capture_ns)
        ran.append(pipeline.detections > before)
        stamps.append(frame.capture_ns)
    last = None
    for k, (detected, had_crops, stamp) in enumerate(zip(ran, tracked, stamps)):
        due = not had_crops or last is None or stamp - last >= 100_000_000
        assert detected or not due, f"frame {k}: the detector was due by media time and did not run"
        last = stamp if detected else last
    # At 60 fps a 0.1 s period spans 6 frames of media time; on the wall clock each frame here takes longer.
    assert ran.count(False) >= 8, f"the person was not tracked between detections: {ran}"
    assert np.all(np.diff(stamps) == np.diff([START_NS + round(k * 1e9 / 60) for k in range(16)]))
