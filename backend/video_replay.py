"""Replay of a synchronised multi-camera recording through the real sensors and the backend, in media time.

One `SensorPipeline` per video (the device's own code, `edgepose.device.app.pipeline_factory`, with the real
models on the CPU; one detector and one pose net serve every camera, each camera keeps its own crop tracker)
and the backend `Pipeline`, in one process and without sockets. Each video is played on the media clock
(`edgepose.device.sources`: frame k stamped start + its media time, every frame in order), and step k takes
frame k of every video: each sensor makes its Frame2D (carrying k as source_index), the set goes through the
wire codec as it would over ZeroMQ into `Pipeline.step`, and the feedback that step aims at frame k + 1 goes
back through the codec to each sensor, which fuses it into frame k + 1 (it checks the target time itself, as
on the board). Only the stage timings read a clock, and nothing depends on them, so a recording gives the
same output on every run.
"""
import logging
import os
import time
from typing import Callable, Dict, Iterator, List, NamedTuple, Optional, Sequence

import cv2
from edgepose.device.app import model_stages, pipeline_factory
from edgepose.device.models_fetch import SOURCES as MODEL_SOURCES
from edgepose.device.pipeline import SensorPipeline
from edgepose.device.sources import LatestFrameSource, open_source
from edgepose.proto import wire
from edgepose.proto.camera import Camera

from .detections import DetectionsError, match_cameras
from .jsonl import JsonlWriter
from .pipeline import Pipeline, StepResult, pipeline_from_config, single_threaded_blas
from .progress import Progress
from .replay import EPOCH_NS
from .sync import FrameSet
from .warmup import warmed

log = logging.getLogger(__name__)
VIDEO_EXTENSIONS = (".mp4", ".avi", ".mov", ".mkv", ".m4v", ".webm")


class VideoReplayError(ValueError):
    """A recording or model folder that cannot be replayed; the message names it and the fix."""


class Video(NamedTuple):
    """One camera's recording: its path, frame rate, frame count (as the container says) and size."""

    path: str
    fps: float
    frames: int
    size: tuple


def find_videos(folder: str, cameras: Sequence[str]) -> Dict[str, Video]:
    """Calibration camera name -> its video in `folder` (cam01.mp4 -> cam_01, by `detections.match_cameras`);
    all at one frame rate, since replay pairs them by frame index."""
    if not os.path.isdir(folder):
        raise VideoReplayError(f"--videos {folder!r}: not a directory; give the folder of one video per camera")
    names = sorted(n for n in os.listdir(folder) if n.lower().endswith(VIDEO_EXTENSIONS))
    if not names:
        raise VideoReplayError(f"--videos {folder!r}: no videos ({', '.join(VIDEO_EXTENSIONS)})")
    stems = {os.path.splitext(n)[0]: n for n in names}
    try:
        mapping = match_cameras(list(stems), list(cameras))
    except DetectionsError as exc:
        raise VideoReplayError(str(exc).replace("detections name", "the videos name")) from None
    videos = {camera: _probe(os.path.join(folder, stems[stem])) for stem, camera in sorted(mapping.items())}
    rates = sorted({video.fps for video in videos.values()})
    if len(rates) > 1:
        raise VideoReplayError(f"--videos {folder!r}: the videos run at {rates} fps, so frame k of each is not "
                               "the same instant; re-encode them to one frame rate")
    return videos


def _probe(path: str) -> Video:
    capture = cv2.VideoCapture(path)
    try:
        if not capture.isOpened():
            raise VideoReplayError(f"video {path!r}: OpenCV cannot decode it (check the file and its codec)")
        fps = capture.get(cv2.CAP_PROP_FPS) or 0.0
        if not fps > 0:
            raise VideoReplayError(f"video {path!r}: no frame rate in the container; re-encode it with one")
        size = (int(capture.get(cv2.CAP_PROP_FRAME_WIDTH)), int(capture.get(cv2.CAP_PROP_FRAME_HEIGHT)))
        return Video(path, fps, int(capture.get(cv2.CAP_PROP_FRAME_COUNT)), size)
    finally:
        capture.release()


def models_section(folder: str) -> Dict[str, Dict[str, Optional[str]]]:
    """The sensor config's `models:` for the models `edgepose models fetch` put in `folder` (CPU files)."""
    section = {source.role: {"spec": os.path.join(folder, source.spec_file), "cpu": os.path.join(folder, source.file),
                             "edgetpu": None} for source in MODEL_SOURCES}
    missing = [path for entry in section.values() for path in (entry["spec"], entry["cpu"]) if not os.path.isfile(path)]
    if missing:
        raise VideoReplayError(f"models not found ({', '.join(missing)}): run `edgepose models fetch --dir {folder}`")
    return section


class VideoStep(NamedTuple):
    """Step k of a replay: the video frame index, the sensors' Frame2D as the backend decoded them, what each
    sensor did with the feedback it had ("used", "stale", "unmatched", "none"), and the backend's result."""

    index: int
    frames: Dict[str, wire.Frame2D]
    feedback: Dict[str, str]
    result: StepResult


def sensor_pipelines(cameras: Sequence[str], sensor_config: Dict[str, object],
                     stages: Optional[Callable[[], tuple]] = None) -> Dict[str, SensorPipeline]:
    """One SensorPipeline per camera from an effective sensor config (its id replaced by the camera's name),
    sharing one detector and one pose stage (`stages()`; default the config's real models on the CPU)."""
    det = sensor_config["detector"]
    make = stages or model_stages(sensor_config["models"], "cpu", score_threshold=det["score_threshold"],
                                  nms_iou=det["nms_iou"])
    detector, pose, models_id = make()
    return {name: pipeline_factory(dict(sensor_config, sensor={"id": name}))(detector, pose, models_id)
            for name in cameras}


def _next_frames(sources: Dict[str, LatestFrameSource]) -> Optional[dict]:
    """The next frame of every source, or None once any of them has ended."""
    frames = {}
    for name, source in sources.items():
        frame = None
        while frame is None:
            frame = source.get(timeout=1.0)
            if frame is None and source.ended:
                return None
        frames[name] = frame
    return frames


def replay_videos(videos: Dict[str, Video], sensors: Dict[str, SensorPipeline], pipeline: Pipeline, *,
                  start_ns: int = EPOCH_NS, max_frames: Optional[int] = None) -> Iterator[VideoStep]:
    """Yield one VideoStep per video frame index, from 0 until the shortest video (or `max_frames`) ends.

    The backend's step k goes out at media time t_k + one frame period, the moment frame k + 1 is captured:
    its delay estimate is then one period and it aims the feedback at frame k + 1."""
    names = list(videos)
    if sorted(names) != sorted(sensors) or not set(names) <= set(pipeline.sensor_ids):
        raise VideoReplayError(f"videos {names}, sensors {list(sensors)} and calibration cameras "
                               f"{list(pipeline.sensor_ids)} do not match: one video and sensor per camera")
    period_ns = int(round(1e9 / videos[names[0]].fps))
    sources = {name: open_source(videos[name].path, media_start_ns=start_ns) for name in names}
    feedback: Dict[str, Optional[wire.Feedback2D]] = dict.fromkeys(names)
    try:
        index = 0
        while max_frames is None or index < max_frames:
            frames = _next_frames(sources)
            if frames is None:
                break
            sent, outcomes = {}, {}
            for name in names:
                frame = frames[name]
                message, use = sensors[name].process(frame.image, frame.capture_ns, feedback[name])
                message = message._replace(send_ns=frame.capture_ns, stage_ms=dict(message.stage_ms, capture=0.0),
                                           source_index=frame.index)
                outcomes[name] = use.outcome
                try:
                    sent[name] = wire.encode_frame2d(message)
                except wire.WireError as exc:   # as on the sensor: not sent, the set goes without it
                    log.warning("%s frame %d not sent: %s", name, frame.index, exc)
            received = dict(zip(sent, wire.decode_frame2d_many(list(sent.values()))))
            time_ns = max(f.capture_ns for f in frames.values())
            result = pipeline.step(FrameSet(time_ns=time_ns, frames=received), now_ns=time_ns + period_ns)
            feedback = {name: wire.decode_feedback2d(result.feedback_payloads[name])
                        if name in result.feedback_payloads else None for name in names}
            yield VideoStep(frames[names[0]].index, received, outcomes, result)
            index += 1
    finally:
        for source in sources.values():
            source.stop()


class ReplaySummary(NamedTuple):
    """Counts of one replay: frames, persons written, per camera the feedback outcomes, and the wall time."""

    frames: int
    persons: int
    feedback: Dict[str, Dict[str, int]]
    seconds: float

    def as_dict(self) -> Dict[str, object]:
        return {"frames": self.frames, "persons": self.persons, "feedback": self.feedback,
                "seconds": round(self.seconds, 2), "fps": round(self.frames / max(self.seconds, 1e-9), 2)}


def run(videos: Dict[str, Video], sensors: Dict[str, SensorPipeline], pipeline: Pipeline,
        write: Callable[[VideoStep, float], None], *, start_ns: int = EPOCH_NS,
        max_frames: Optional[int] = None, report: Optional[Callable[[int, int], None]] = None) -> ReplaySummary:
    """Replay and hand each step with its media time in seconds to `write`; returns the counts."""
    total = min(v.frames for v in videos.values())
    total = total if max_frames is None else min(total, max_frames)
    outcomes: Dict[str, Dict[str, int]] = {name: {} for name in videos}
    frames = persons = 0
    report = report or Progress("replay")
    began = time.perf_counter()
    for step in replay_videos(videos, sensors, pipeline, start_ns=start_ns, max_frames=max_frames):
        write(step, (step.result.skeletons.time_ns - start_ns) / 1e9)
        frames += 1
        persons += len(step.result.skeletons.ids)
        for name, outcome in step.feedback.items():
            outcomes[name][outcome] = outcomes[name].get(outcome, 0) + 1
        if report is not None:
            report(frames, max(total, frames))
    return ReplaySummary(frames, persons, outcomes, time.perf_counter() - began)


def size_warnings(videos: Dict[str, Video], calibrated: Dict[str, tuple]) -> List[str]:
    """One line per video whose size is not its camera's calibrated size (the live backend would drop its
    frames as `wrong_size`; replay goes on, taking the pixels as the calibration's), with the command that
    fits the calibration to a re-encoded video."""
    return [f"camera {name}: video {video.path} is {video.size[0]}x{video.size[1]}, the calibration says "
            f"{calibrated[name][0]}x{calibrated[name][1]}; if the video is a re-encode of the calibrated images, "
            "`edgepose calibration convert CAL OUT --videos DIR` fits the calibration to it"
            for name, video in videos.items() if tuple(video.size) != tuple(calibrated[name])]


def replay_to_jsonl(path: str, cameras: Sequence[Camera], videos: Dict[str, Video], sensor_config: Dict[str, object],
                    backend_config: Dict[str, object], *, feedback: bool, skeleton_model: Optional[bool] = None,
                    min_hits: Optional[int] = None, frames: Optional[int] = None,
                    on_step: Optional[Callable[[VideoStep], None]] = None) -> ReplaySummary:
    """`run` of the effective configs into the JSON lines file `path` (lines numbered by video frame), feedback
    on or off on both sides; `skeleton_model` None keeps the backend config's; `on_step(step)` sees every step
    (the evaluation keeps the sensors' 2D)."""
    fps = next(iter(videos.values())).fps
    overrides = {} if min_hits is None else {"min_hits": min_hits}
    if skeleton_model is not None:
        overrides["skeleton_model"] = skeleton_model
    single_threaded_blas()
    pipeline = warmed(lambda rig: pipeline_from_config(rig, backend_config, feedback=feedback, default_delay_s=1.0 / fps,
                                                       **overrides), [c for c in cameras if c.name in videos])
    sensors = sensor_pipelines(list(videos), dict(sensor_config, feedback=dict(sensor_config["feedback"],
                                                                               enabled=feedback)))
    writer = JsonlWriter(path)

    def write(step: VideoStep, t: float) -> None:
        writer.write(step.result.skeletons, frame=step.index, t=t)
        if on_step is not None:
            on_step(step)
    try:
        return run(videos, sensors, pipeline, write, max_frames=frames)
    finally:
        writer.close()
