"""Frame sources on real files: a video written with cv2.VideoWriter, a folder of images, a source that
vanishes and comes back."""
import os
import shutil
import threading
import time

import cv2
import numpy as np
import pytest
from edgepose.device import sources
from helpers_devapp import level, write_images, write_video


def take_all(source, timeout=5.0):
    frames = []
    deadline = time.monotonic() + timeout
    while not source.ended and time.monotonic() < deadline:
        frame = source.get(timeout=0.5)
        if frame is not None:
            frames.append(frame)
    return frames


def test_video_file_every_frame_in_order_unpaced(tmp_path):
    path = write_video(str(tmp_path / "clip.avi"), frames=20)
    source = sources.open_source(path, pace=False)
    try:
        frames = take_all(source)
    finally:
        source.stop()
    assert [f.index for f in frames] == list(range(20))
    assert source.dropped == 0
    for f in frames:
        assert f.image.shape == (120, 160, 3) and f.image.dtype == np.uint8
        assert abs(level(f.image) - f.index * 8) <= 4  # the content is this frame's
    stamps = [f.capture_ns for f in frames]
    assert stamps == sorted(stamps)
    assert stamps[0] > 1.6e18  # UTC nanoseconds (after 2020), not the file's own time


def test_unpaced_frame_is_stamped_when_handed_over(tmp_path):
    source = sources.open_source(write_video(str(tmp_path / "clip.avi"), frames=3), pace=False)
    try:
        source.get(timeout=2.0)
        asked_ns = time.time_ns()        # the reader has read ahead meanwhile and waits for the slot
        frame = source.get(timeout=2.0)
        assert frame.capture_ns >= asked_ns  # stamped when handed over, not when it was read ahead
    finally:
        source.stop()


class StepClock:
    """A clock whose time moves only when the code under test sleeps (or a test advances it)."""

    def __init__(self, start_ns=10 ** 18):
        self.now_ns = start_ns
        self.slept = []

    def monotonic_ns(self):
        return self.now_ns

    def time_ns(self):
        return self.now_ns

    def sleep(self, seconds):
        self.slept.append(seconds)
        self.now_ns += int(round(seconds * 1e9))


def test_video_paced_at_file_fps(tmp_path):
    path = write_video(str(tmp_path / "clip.avi"), frames=10, fps=20.0)
    clock = StepClock()
    reader = sources.VideoFileReader(path, pace=True, clock=clock)
    try:
        frames = [reader.read() for _ in range(10)]
        assert reader.read() is None
    finally:
        reader.close()
    stamps = np.array([f.capture_ns for f in frames])
    assert [f.index for f in frames] == list(range(10))
    assert np.all(np.diff(stamps) == 50_000_000)      # frame k released at start + k / 20 s, stamped then
    assert sum(clock.slept) == pytest.approx(0.45)
    clock.now_ns += 2_000_000_000                       # a consumer 2 s late: no sleeping to catch up
    reader = sources.VideoFileReader(path, pace=True, clock=clock)
    try:
        reader.read()
        clock.now_ns += 1_000_000_000
        before = len(clock.slept)
        reader.read()
        assert len(clock.slept) == before
    finally:
        reader.close()


def test_image_folder_sorted_and_skips_unreadable(tmp_path):
    folder = write_images(str(tmp_path / "imgs"), frames=5)
    (tmp_path / "imgs" / "img_0002b.png").write_bytes(b"not a png")
    (tmp_path / "imgs" / "notes.txt").write_text("ignored")
    reader = sources.ImageFolderReader(folder)
    frames = []
    frame = reader.read()
    while frame is not None:
        frames.append(frame)
        frame = reader.read()
    assert [f.index for f in frames] == list(range(5))
    assert [round(level(f.image) / 8) for f in frames] == [0, 1, 2, 3, 4]
    assert reader.skipped == 1


def test_bad_sources_name_the_problem(tmp_path):
    (tmp_path / "empty").mkdir()
    (tmp_path / "bad.avi").write_bytes(b"\0" * 64)
    cases = ((tmp_path / "missing.avi", "not an image folder"), (tmp_path / "empty", "no images"),
             (tmp_path / "bad.avi", "cannot decode"))
    for path, message in cases:
        with pytest.raises(sources.SourceError, match=message):
            sources.open_source(str(path))


def test_check_image_rejects_wrong_shapes_and_types():
    sources.check_image(np.zeros((4, 4, 3), np.uint8), "x")
    for bad in (np.zeros((4, 4), np.uint8), np.zeros((4, 4, 3), np.float32), np.zeros((0, 4, 3), np.uint8),
                None):
        with pytest.raises(sources.SourceError, match="thing: expected an HxWx3 uint8"):
            sources.check_image(bad, "thing")


class TwoClocks:
    """UTC and CLOCK_MONOTONIC standing still at different readings, as they differ on a real machine."""

    utc_ns = 1_700_000_000_000_000_000
    monotonic = 5_000_123_456_789   # sub-millisecond: V4L2 stamps to the microsecond

    def time_ns(self):
        return self.utc_ns

    def monotonic_ns(self):
        return self.monotonic


def test_monotonic_timestamp_converted_to_utc(monkeypatch):
    clocks = TwoClocks()
    monkeypatch.setattr(sources, "time", clocks)   # the clocks read still: the arithmetic is exact
    grab_ns = clocks.utc_ns
    for age_ns in (20_000_000, 900_000_000):   # a buffer stamped 20 ms (0.9 s) before the grab
        stamp_ms = (clocks.monotonic - age_ns) / 1e6
        assert sources.monotonic_ms_to_utc_ns(stamp_ms, grab_ns) == grab_ns - age_ns
    too_old_ms = (clocks.monotonic - 1_500_000_000) / 1e6   # beyond MAX_TIMESTAMP_SKEW_NS (1 s): implausible
    assert sources.monotonic_ms_to_utc_ns(too_old_ms, grab_ns) == grab_ns
    assert sources.monotonic_ms_to_utc_ns(0.0, grab_ns) == grab_ns  # no stamp: clock at grab
    assert sources.monotonic_ms_to_utc_ns(1234.0, grab_ns) == grab_ns  # a file position, not a clock


def test_slow_consumer_gets_newest_frame_never_a_queue(tmp_path):
    """A paced folder hands frames over as a camera does: a consumer that comes after five were captured gets
    the newest, the four it missed were overwritten (counted), not queued, and the last one is not lost."""
    folder = write_images(str(tmp_path / "imgs"), frames=5)
    source = sources.open_source(folder, fps=100.0, pace=True)
    try:
        wait_until(lambda: source.captured == 5)   # a queue (a capture waiting for its consumer) stops at 1
        frame = source.get(timeout=1.0)
        assert frame.index == 4 and round(level(frame.image) / 8) == 4   # the newest, with its own image
        assert source.dropped == 4
        wait_until(lambda: source.ended)
        assert source.ended and source.get(timeout=0.1) is None
    finally:
        source.stop()


class FlakyCamera:
    """A live source on a real video file at `path` that is lost when the file ends (as an unplugged camera
    is); opening fails while the file is missing."""

    def __init__(self, path):
        if not os.path.exists(path):
            raise sources.SourceLost(f"{path}: gone")
        self._reader = sources.VideoFileReader(path, pace=False)

    def read(self):
        frame = self._reader.read()
        if frame is None:
            raise sources.SourceLost("end of file")
        return frame

    def close(self):
        self._reader.close()


def place(src, dst):
    """Make `dst` appear whole at once (a half-copied video would be a different test)."""
    shutil.copy(src, dst + ".part")
    os.replace(dst + ".part", dst)


def wait_until(condition, timeout=10.0):
    """Poll `condition` until it holds or `timeout` s passed (a bound for a loaded machine, not a timing
    claim); the caller asserts it afterwards."""
    deadline = time.monotonic() + timeout
    while not condition() and time.monotonic() < deadline:
        time.sleep(0.01)


def test_vanished_source_is_reopened_with_backoff(tmp_path):
    spare = write_video(str(tmp_path / "spare.avi"), frames=5)
    path = str(tmp_path / "cam.avi")
    source = sources.LatestFrameSource(lambda: FlakyCamera(path), live=True, name="flaky",
                                       wait_for_consumer=True, backoff_s=0.05, max_backoff_s=0.2).start()
    try:
        wait_until(lambda: source.open_failures >= 3)  # missing at start: retried, not crashed
        assert source.open_failures >= 3 and source.captured == 0
        assert not source.ended
        place(spare, path)
        first = [source.get(timeout=10.0) for _ in range(3)]
        # Gone before its end is read, whichever thread runs first: with frame 2 taken the capture thread holds
        # at most frame 3 in the slot and frame 4 read, waiting for the slot, so it reads the end only after
        # frame 3 is taken below (the open reader reads the unlinked file); the reopening then fails.
        os.remove(path)
        first += [source.get(timeout=10.0) for _ in range(2)]
        assert [f.index for f in first] == [0, 1, 2, 3, 4]
        failures = source.open_failures
        wait_until(lambda: source.losses >= 1 and source.open_failures >= failures + 2)
        assert source.losses == 1
        assert source.open_failures >= failures + 2
        threading.Timer(0.1, place, (spare, path)).start()
        again = [source.get(timeout=10.0) for _ in range(5)]
        assert [f.index for f in again] == [5, 6, 7, 8, 9]  # numbering goes on across reopenings
        assert [round(level(f.image) / 8) for f in again] == [0, 1, 2, 3, 4]
    finally:
        source.stop()
    assert source.ended


def test_missing_camera_is_retried_not_fatal():
    source = sources.open_source("/dev/video-edgepose-test-missing", backoff_s=0.05, max_backoff_s=0.1)
    try:
        assert source.get(timeout=0.4) is None
        wait_until(lambda: source.open_failures >= 2)   # retried (however slowly a loaded machine runs it)
        assert source.open_failures >= 2
        assert not source.ended
    finally:
        source.stop()


def test_camera_reader_stamps_and_warns_through_a_real_capture_backend(tmp_path, caplog):
    """CameraReader on OpenCV's file backend (no V4L2 device here): the driver ignores the requested size
    (warned), and the position in ms is no monotonic clock, so the clock at grab is used."""
    path = write_video(str(tmp_path / "clip.avi"), frames=3)
    reader = sources.CameraReader(path, width=640, height=480, api=cv2.CAP_ANY)
    try:
        assert "asked for 640x480, the driver gives 160x120" in caplog.text
        before = time.time_ns()
        frames = [reader.read() for _ in range(3)]
        assert [f.index for f in frames] == [0, 1, 2]
        assert all(before <= f.capture_ns <= time.time_ns() for f in frames)
        with pytest.raises(sources.SourceLost, match="read failed after 3 frames"):
            reader.read()
    finally:
        reader.close()
