"""Frame sources: a V4L2 camera, a video file or a folder of images, behind one small interface.

A *reader* (`CameraReader`, `VideoFileReader`, `ImageFolderReader`) blocks until its next frame and returns a
`Frame`, or None at the end of a finite stream; a live source that fails raises `SourceLost`.
`LatestFrameSource` runs one reader in a capture thread and keeps only the newest frame, so a slow consumer
always gets the freshest image and never a queue; it counts the frames it overwrote and reopens a lost live
source with back-off.

Two clocks stamp a file's or folder's frames. The wall clock (default) stamps each frame when it is released,
as a camera would. The media clock (`media_start_ns` = T) stamps frame k with T + its presentation time
(`MediaClock`), hands over every frame in order and never paces or drops: processes given the same T stamp
the same instants of synchronised recordings alike, however fast each of them runs.
"""
import logging
import os
import threading
import time
from typing import Callable, List, NamedTuple, Optional, Tuple, Union

import cv2
import numpy as np

log = logging.getLogger(__name__)

IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp")
# A driver timestamp further than this from the wall clock at grab is not trusted (some drivers report 0 or
# another clock); the clock at grab is used instead.
MAX_TIMESTAMP_SKEW_NS = 1000000000


class Frame(NamedTuple):
    """One image with its capture time (integer ns UTC) and its number in the stream (0, 1, ...)."""

    image: np.ndarray
    capture_ns: int
    index: int


class SourceLost(RuntimeError):
    """A live source stopped delivering frames (unplugged camera, dead driver); it may come back."""


class SourceError(ValueError):
    """A source cannot be used as configured (missing file, empty folder, unreadable video)."""


def check_image(image: Optional[np.ndarray], what: str) -> np.ndarray:
    """Return `image` if it is a non-empty HxWx3 uint8 array, else raise SourceError naming `what`."""
    if not isinstance(image, np.ndarray) or image.dtype != np.uint8 or image.ndim != 3 \
            or image.shape[2] != 3 or image.shape[0] == 0 or image.shape[1] == 0:
        shape = getattr(image, "shape", None)
        dtype = getattr(image, "dtype", type(image).__name__)
        raise SourceError(f"{what}: expected an HxWx3 uint8 BGR image, got shape {shape} dtype {dtype}")
    return image


def monotonic_ms_to_utc_ns(stamp_ms: float, grab_ns: int) -> int:
    """Convert a CLOCK_MONOTONIC buffer timestamp in ms (V4L2) to UTC ns; `grab_ns` when implausible."""
    if stamp_ms <= 0:
        return grab_ns
    stamp_ns = int(round(stamp_ms * 1e6)) + (time.time_ns() - time.monotonic_ns())
    if abs(stamp_ns - grab_ns) > MAX_TIMESTAMP_SKEW_NS:
        return grab_ns
    return stamp_ns


class CameraReader:
    """A live camera through OpenCV's V4L2 backend (device path such as /dev/video0, or an index).

    Requests `width` x `height` at `fps` with `fourcc` (the Coral OV5645 camera offers YUYV 640x480,
    1280x720, 1920x1080 at 30 fps); OpenCV converts to BGR. The capture time is the driver's buffer
    timestamp (monotonic clock, shifted to UTC) when plausible, else the clock when the frame was read.
    `api` is the OpenCV backend (cv2.CAP_V4L2 on the board).
    """

    def __init__(self, device: Union[str, int], width: int = 640, height: int = 480, fps: float = 30.0,
                 fourcc: str = "YUYV", api: int = cv2.CAP_V4L2):
        self.device = device
        self.size = (int(width), int(height))
        self._cap = cv2.VideoCapture(device, api)
        if not self._cap.isOpened():
            self._cap.release()
            raise SourceLost(f"camera {device!r}: cannot open (is it plugged in, and is the path right?)")
        self._cap.set(cv2.CAP_PROP_FOURCC, cv2.VideoWriter_fourcc(*fourcc))
        self._cap.set(cv2.CAP_PROP_FRAME_WIDTH, width)
        self._cap.set(cv2.CAP_PROP_FRAME_HEIGHT, height)
        self._cap.set(cv2.CAP_PROP_FPS, fps)
        got = (int(self._cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(self._cap.get(cv2.CAP_PROP_FRAME_HEIGHT)))
        if got != self.size:
            log.warning("camera %r: asked for %dx%d, the driver gives %dx%d (check camera.width/height)",
                        device, width, height, got[0], got[1])
        self._index = 0

    def read(self) -> Frame:
        ok, image = self._cap.read()
        grab_ns = time.time_ns()
        if not ok or image is None:
            raise SourceLost(f"camera {self.device!r}: read failed after {self._index} frames")
        capture_ns = monotonic_ms_to_utc_ns(self._cap.get(cv2.CAP_PROP_POS_MSEC), grab_ns)
        frame = Frame(check_image(image, f"camera {self.device!r}"), capture_ns, self._index)
        self._index += 1
        return frame

    def close(self) -> None:
        self._cap.release()


class MediaClock:
    """Media-time stamps: frame k of a recording is stamped `start_ns` + its presentation time in integer ns.

    The presentation time is the container's (`pts_ms`, OpenCV's CAP_PROP_POS_MSEC after the read, counted
    from the first frame's) while it rises from frame to frame; a source without one (an image folder), or a
    container whose times stop rising, gets k / fps from the first frame without a usable time on (logged once)."""

    def __init__(self, start_ns: int, fps: float, name: str):
        if isinstance(start_ns, bool) or not isinstance(start_ns, int) or start_ns <= 0:
            raise SourceError(f"{name}: media start {start_ns!r} ns must be a positive integer (ns UTC, "
                              "e.g. `date +%s%N`)")
        if not fps > 0:
            raise SourceError(f"{name}: frame rate {fps!r} is unknown: media time needs a positive fps "
                              "(set camera.fps for an image folder)")
        self.start_ns = start_ns
        self.period_ns = 1e9 / fps
        self.name = name
        self._last_ns: Optional[int] = None                     # the last container time used
        self._origin_ms: Optional[float] = None                 # the first frame's container time
        self._counted_from: Optional[Tuple[int, int]] = None   # (first counted frame, its media ns)

    def stamp(self, index: int, pts_ms: Optional[float] = None) -> int:
        """The capture time of frame `index` whose container time is `pts_ms` (None: none)."""
        if self._counted_from is None:
            if pts_ms is not None and self._origin_ms is None:
                self._origin_ms = pts_ms   # OpenCV 4 reports 0 after the first read, OpenCV 3 the next frame's time
            pts_ns = None if pts_ms is None else int(round((pts_ms - self._origin_ms) * 1e6))
            if pts_ns is not None and pts_ns >= 0 and (self._last_ns is None or pts_ns > self._last_ns):
                self._last_ns = pts_ns
                return self.start_ns + pts_ns
            if pts_ms is not None:
                log.warning("%s: frame %d has presentation time %r ms after %r ns: counting frames at %.3f fps "
                            "from here", self.name, index, pts_ms, self._last_ns, 1e9 / self.period_ns)
            after = 0 if self._last_ns is None else int(round(self._last_ns + self.period_ns))
            self._counted_from = (index, after)
        first, first_ns = self._counted_from
        return self.start_ns + first_ns + int(round((index - first) * self.period_ns))


class SystemClock:
    """The clocks a file reader paces and stamps by; tests pass their own object with these three methods."""

    monotonic_ns = staticmethod(time.monotonic_ns)
    time_ns = staticmethod(time.time_ns)
    sleep = staticmethod(time.sleep)


class _Pacer:
    """Sleeps so that frame k is released no earlier than start + k / fps (no pacing when fps is None)."""

    def __init__(self, fps: Optional[float], clock=SystemClock):
        self._period_ns = int(1e9 / fps) if fps else 0
        self._clock = clock
        self._start_ns = clock.monotonic_ns()

    def wait(self, index: int) -> None:
        if self._period_ns:
            delay_ns = self._start_ns + index * self._period_ns - self._clock.monotonic_ns()
            if delay_ns > 0:
                self._clock.sleep(delay_ns / 1e9)


class VideoFileReader:
    """A video file, paced at its own frame rate (`pace=True`, as a camera would deliver it) or as fast as
    it decodes. File timestamps are not wall-clock times, so the capture time is the clock at grab; with
    `media_start_ns` it is that plus the frame's presentation time (`MediaClock`), and nothing is paced.
    `clock`: where the time comes from (SystemClock)."""

    def __init__(self, path: str, pace: bool = True, media_start_ns: Optional[int] = None, clock=SystemClock):
        if not os.path.isfile(path):
            raise SourceError(f"video {path!r}: no such file "
                              f"(give a video file, an image folder or a camera)")
        self.path = path
        self._cap = cv2.VideoCapture(path)
        if not self._cap.isOpened():
            self._cap.release()
            raise SourceError(f"video {path!r}: OpenCV cannot decode it (check the file and its codec)")
        self.fps = self._cap.get(cv2.CAP_PROP_FPS) or 0.0
        self.media_clock = None  # type: Optional[MediaClock]
        if media_start_ns is not None:
            self.media_clock = MediaClock(media_start_ns, self.fps, f"video {path!r}")
            pace = False
        self._clock = clock
        self._pacer = _Pacer(self.fps if pace and self.fps > 0 else None, clock)
        self._index = 0

    def read(self) -> Optional[Frame]:
        ok, image = self._cap.read()
        if not ok or image is None:
            return None
        if self.media_clock is not None:
            capture_ns = self.media_clock.stamp(self._index, self._cap.get(cv2.CAP_PROP_POS_MSEC))
        else:
            self._pacer.wait(self._index)
            capture_ns = self._clock.time_ns()
        frame = Frame(check_image(image, f"video {self.path!r} frame {self._index}"), capture_ns, self._index)
        self._index += 1
        return frame

    def close(self) -> None:
        self._cap.release()


def list_images(folder: str) -> List[str]:
    """The image files in `folder`, sorted by name."""
    if not os.path.isdir(folder):
        raise SourceError(f"image folder {folder!r}: not a directory")
    names = sorted(n for n in os.listdir(folder) if n.lower().endswith(IMAGE_EXTENSIONS))
    if not names:
        raise SourceError(f"image folder {folder!r}: no images ({', '.join(IMAGE_EXTENSIONS)})")
    return [os.path.join(folder, n) for n in names]


class ImageFolderReader:
    """The images of a folder in name order, optionally paced at `fps`; capture time is the clock at read,
    or with `media_start_ns` that plus k / `media_fps` for the k-th image (not paced).
    An unreadable file is skipped with a warning and counted in `skipped`."""

    def __init__(self, folder: str, fps: Optional[float] = None, media_start_ns: Optional[int] = None,
                 media_fps: Optional[float] = None):
        self.paths = list_images(folder)
        self.skipped = 0
        self.media_clock = None  # type: Optional[MediaClock]
        if media_start_ns is not None:
            self.media_clock = MediaClock(media_start_ns, media_fps or 0.0, f"image folder {folder!r}")
            fps = None
        self._pacer = _Pacer(fps)
        self._next = 0
        self._index = 0

    def read(self) -> Optional[Frame]:
        while self._next < len(self.paths):
            path = self.paths[self._next]
            self._next += 1
            image = cv2.imread(path, cv2.IMREAD_COLOR)
            if image is None:
                self.skipped += 1
                log.warning("image %r: cannot decode, skipped", path)
                continue
            if self.media_clock is not None:
                capture_ns = self.media_clock.stamp(self._index)
            else:
                self._pacer.wait(self._index)
                capture_ns = time.time_ns()
            frame = Frame(check_image(image, f"image {path!r}"), capture_ns, self._index)
            self._index += 1
            return frame
        return None

    def close(self) -> None:
        self._next = len(self.paths)


class LatestFrameSource:
    """Runs a reader in a capture thread and hands its frames over through one slot (never a queue).

    `open_reader()` builds the reader (raising SourceLost or SourceError if it cannot). With `live=True`
    (a camera) a lost or ended source is reopened, failed openings are retried with back-off from
    `backoff_s` doubling to `max_backoff_s`, and both are logged and counted; otherwise the end of the
    stream ends the source. With `wait_for_consumer=False` a new frame overwrites one not yet taken (counted
    in `dropped`), so a slow consumer always gets the newest; with True the capture thread waits until the
    slot is free (every frame of a file, as fast as the consumer goes), and each frame is stamped when it is
    handed over (a file read ahead has no capture moment of its own). With `media_time=True` the reader
    stamps media time (`MediaClock`): every frame is handed over in order and its stamp stands.
    `recorded=True` (a file or folder; implied by media time) says that `Frame.index` numbers the frames of a
    recording, which the sensor sends as Frame2D.source_index.
    Counters: `captured`, `dropped`, `invalid` (frames that failed validation), `losses`, `open_failures`.
    `Frame.index` counts frames across reopenings.
    """

    def __init__(self, open_reader: Callable[[], object], live: bool, name: str = "source",
                 wait_for_consumer: bool = False, backoff_s: float = 0.5, max_backoff_s: float = 5.0,
                 media_time: bool = False, recorded: bool = False):
        self.name = name
        self.live = live
        self.media_time = media_time
        self.recorded = recorded or media_time
        self.captured = 0
        self.dropped = 0
        self.invalid = 0
        self.losses = 0
        self.open_failures = 0
        self._open_reader = open_reader
        self._wait_for_consumer = wait_for_consumer or media_time
        self._stamp_on_get = wait_for_consumer and not media_time
        self._backoff_s = backoff_s
        self._max_backoff_s = max_backoff_s
        self._cond = threading.Condition()
        self._latest = None  # type: Optional[Frame]
        self._ended = False
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="capture", daemon=True)

    def start(self) -> "LatestFrameSource":
        self._thread.start()
        return self

    @property
    def ended(self) -> bool:
        """True once the source is exhausted or stopped and its last frame taken."""
        with self._cond:
            return self._ended and self._latest is None

    def get(self, timeout: float = 1.0) -> Optional[Frame]:
        """The newest frame not yet taken, waiting up to `timeout` s; None on timeout or at the end."""
        with self._cond:
            self._cond.wait_for(lambda: self._latest is not None or self._ended, timeout)
            frame, self._latest = self._latest, None
            self._cond.notify_all()
        if frame is not None and self._stamp_on_get:
            frame = frame._replace(capture_ns=time.time_ns())
        return frame

    def stop(self, timeout: float = 2.0) -> None:
        """Stop the capture thread. The join is bounded: a reader stuck in a driver call is left to end with
        the process (the thread is a daemon)."""
        self._stop.set()
        with self._cond:
            self._ended = True
            self._cond.notify_all()
        if self._thread.is_alive():
            self._thread.join(timeout)

    def _publish(self, frame: Frame) -> None:
        with self._cond:
            if self._wait_for_consumer:
                self._cond.wait_for(lambda: self._latest is None or self._stop.is_set())
            if self._stop.is_set():
                return
            if self._latest is not None:
                self.dropped += 1
            self._latest = frame
            self.captured += 1
            self._cond.notify_all()

    def _run(self) -> None:
        delay = self._backoff_s
        index = 0
        try:
            while not self._stop.is_set():
                try:
                    reader = self._open_reader()
                except SourceLost as exc:
                    if not self.live:
                        raise
                    self.open_failures += 1
                    log.warning("%s: %s; retrying in %.1f s (failed openings: %d)",
                                self.name, exc, delay, self.open_failures)
                    self._stop.wait(delay)
                    delay = min(delay * 2.0, self._max_backoff_s)
                    continue
                delay = self._backoff_s
                index = self._pump(reader, index)
                if not self.live:
                    break
                if not self._stop.is_set():
                    self.losses += 1
                    log.warning("%s: lost after frame %d; reopening (losses: %d)",
                                self.name, index, self.losses)
        except (SourceError, SourceLost):
            log.exception("%s: cannot be used", self.name)
        finally:
            with self._cond:
                self._ended = True
                self._cond.notify_all()

    def _pump(self, reader, index: int) -> int:
        """Read frames until the reader ends, is lost or the source is stopped; returns the next index."""
        try:
            while not self._stop.is_set():
                try:
                    frame = reader.read()
                except (SourceLost, cv2.error) as exc:
                    log.warning("%s: %s", self.name, exc)
                    return index
                except SourceError as exc:
                    self.invalid += 1
                    log.warning("%s: %s; frame dropped", self.name, exc)
                    continue
                if frame is None:
                    return index
                self._publish(frame._replace(index=index))
                index += 1
            return index
        finally:
            reader.close()


def open_source(source: Union[str, int], width: int = 640, height: int = 480, fps: float = 30.0,
                pace: bool = True, backoff_s: float = 0.5, max_backoff_s: float = 5.0,
                media_start_ns: Optional[int] = None) -> LatestFrameSource:
    """A started LatestFrameSource for `source`: an image folder, a video file, or a camera (a /dev path or
    an integer index, at `width` x `height` and `fps`). With `pace` a file plays at its own frame rate (a
    folder at `fps`) and a slow consumer gets the newest frame, as from a camera; without, every frame is
    handed over as fast as the consumer takes it. With `media_start_ns` (the media clock, files and folders
    only) every frame is handed over in order, stamped `media_start_ns` + its media time (a folder at `fps`)."""
    text = str(source)
    media = media_start_ns is not None
    if os.path.isdir(text):
        list_images(text)
        if media:
            MediaClock(media_start_ns, fps, f"image folder {text!r}")  # its checks, before the capture thread
        return LatestFrameSource(lambda: ImageFolderReader(text, fps if pace else None, media_start_ns, fps),
                                 live=False, name="images " + text, wait_for_consumer=not pace,
                                 media_time=media, recorded=True).start()
    if os.path.isfile(text) and not text.startswith("/dev/"):
        VideoFileReader(text, pace=False, media_start_ns=media_start_ns).close()
        return LatestFrameSource(lambda: VideoFileReader(text, pace=pace, media_start_ns=media_start_ns),
                                 live=False, name="video " + text, wait_for_consumer=not pace,
                                 media_time=media, recorded=True).start()
    if not text.isdigit() and not text.startswith("/dev/"):
        raise SourceError(f"source {text!r}: not an image folder, a video file or a camera "
                          "(/dev/videoN or an index); check the path")
    if media:
        raise SourceError(f"source {text!r}: a camera has no media time; the media clock plays a video file "
                          "or an image folder (use the wall clock for a camera)")
    device = int(text) if text.isdigit() else text
    return LatestFrameSource(lambda: CameraReader(device, width, height, fps), live=True,
                             name="camera " + text, backoff_s=backoff_s, max_backoff_s=max_backoff_s).start()
