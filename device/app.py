"""The sensor app: frame source -> pipeline -> PUSH, with the feedback aimed at each frame from SUB, until stopped.

`run_sensor` is the loop; it runs in the calling thread, which is the one inference thread: the stages
(and so their interpreters) are created there and used only there. `sensor_from_config` reads the
effective sensor config (`edgepose.proto.config.load_sensor_config`) and passes plain values on.
"""
import hashlib
import logging
import threading
import time
import zlib
from typing import Callable, Dict, Optional, Sequence, Tuple

import zmq
from edgepose.proto import wire

from .crop_tracker import CropTracker
from .feedback import FeedbackGains
from .feedback_receiver import FeedbackReceiver
from .pipeline import CropPoseStage, FeedbackSettings, HeatmapSettings, SensorPipeline
from .sdnotify import Notifier, WatchdogPinger
from .sender import FrameSender
from .sources import LatestFrameSource, open_source

log = logging.getLogger(__name__)

# (detector stage, pose stage, model set id), built inside the inference thread.
StageFactory = Callable[[], Tuple[object, object, int]]


def model_set_id(paths: Sequence[str]) -> int:
    """crc32 (uint32) of the models' sha256 hex digests in order: one number that names the model set."""
    digests = []
    for path in paths:
        with open(path, "rb") as handle:
            digests.append(hashlib.sha256(handle.read()).hexdigest())
    return zlib.crc32(",".join(digests).encode("ascii")) & 0xFFFFFFFF


class Stats:
    """Counters and per-stage time sums of the sensor loop; `report()` gives one interval's figures."""

    def __init__(self) -> None:
        self.frames = 0
        self.feedback = {"used": 0, "stale": 0, "unmatched": 0, "none": 0}
        self.encode_errors = 0
        self._interval_frames = 0
        self._interval_ms = {name: 0.0 for name in wire.STAGES + ("total",)}
        self._interval_start = time.monotonic()

    def add(self, frame: wire.Frame2D, outcome: str) -> None:
        self.frames += 1
        self.feedback[outcome] += 1
        self._interval_frames += 1
        for name, value in frame.stage_ms.items():
            self._interval_ms[name] += value
        self._interval_ms["total"] += (frame.send_ns - frame.capture_ns) / 1e6

    def report(self) -> Dict[str, object]:
        """fps and mean stage ms since the last report (then restarts the interval)."""
        now = time.monotonic()
        count = max(self._interval_frames, 1)
        figures = {"fps": round(self._interval_frames / max(now - self._interval_start, 1e-9), 2),
                   "ms": {k: round(v / count, 2) for k, v in self._interval_ms.items()}}
        self._interval_frames = 0
        self._interval_ms = dict.fromkeys(self._interval_ms, 0.0)
        self._interval_start = now
        return figures


def _counters(stats: Stats, source: LatestFrameSource, sender: FrameSender,
              receiver: Optional[FeedbackReceiver]) -> Dict[str, object]:
    counters = {
        "frames": stats.frames, "sent": sender.sent, "send_dropped": sender.dropped,
        "encode_errors": stats.encode_errors, "source_dropped": source.dropped,
        "source_invalid": source.invalid,
        "source_losses": source.losses, "source_open_failures": source.open_failures,
        "feedback": dict(stats.feedback),
    }
    if receiver is not None:
        counters["feedback"].update(received=receiver.received, superseded=receiver.superseded,
                                    malformed=receiver.malformed)
    return counters


def run_sensor(pipeline_factory: Callable[[object, object, int], SensorPipeline], make_stages: StageFactory,
               source: LatestFrameSource, sender_endpoint: str, sndhwm: int = 4, linger_ms: int = 200,
               feedback_endpoint: Optional[str] = None, sensor_id: str = "cam1", log_interval_s: float = 5.0,
               max_frames: Optional[int] = None, stop: Optional[threading.Event] = None,
               notifier: Optional[Notifier] = None, stall_s: float = 10.0) -> Dict[str, object]:
    """Run the sensor until the source ends, `max_frames` frames were processed or `stop` is set.

    `make_stages()` builds the detector and pose stages here, in the inference thread; `pipeline_factory`
    wraps them. Feedback is read from `feedback_endpoint` (None: feedback off). Each frame's `send_ns` is
    stamped right before it is offered to the PUSH socket. Returns the final counters (also logged every
    `log_interval_s`). The started `source` is stopped on the way out; sockets close with a bounded linger.
    Under systemd (`notifier`, default from the environment) it reports READY once running, STATUS with
    each statistics line, and pings the watchdog while the loop has gone round within `stall_s` (a lost
    camera is the source's to reopen, not a reason to restart; a hung interpreter is).
    """
    stop = stop or threading.Event()
    notifier = notifier or Notifier()
    context = zmq.Context()
    sender = receiver = None
    stats = Stats()
    heartbeat = [time.monotonic()]
    pinger = WatchdogPinger(notifier, lambda: time.monotonic() - heartbeat[0] < stall_s)
    try:
        detector, pose, models_id = make_stages()
        pipeline = pipeline_factory(detector, pose, models_id)
        sender = FrameSender(sender_endpoint, sndhwm=sndhwm, linger_ms=linger_ms, context=context)
        if feedback_endpoint:
            receiver = FeedbackReceiver(feedback_endpoint, sensor_id, context=context)
        pinger.start()
        notifier.ready(f"sensor {sensor_id}: running")
        next_log = time.monotonic() + log_interval_s
        while not stop.is_set() and (max_frames is None or stats.frames < max_frames):
            heartbeat[0] = time.monotonic()
            if heartbeat[0] >= next_log:
                next_log += log_interval_s
                figures, counters = stats.report(), _counters(stats, source, sender, receiver)
                log.info("sensor %s: %s %s", sensor_id, figures, counters)
                notifier.status(f"{figures['fps']} fps, sent {counters['sent']}, dropped "
                                f"{counters['send_dropped']}, source losses {counters['source_losses']}")
            frame = source.get(timeout=0.5)
            if frame is not None:
                feedback = receiver.poll() if receiver is not None else None
                if feedback is not None and pipeline.feedback is not None:   # the one aimed at this frame
                    feedback = receiver.for_capture(frame.capture_ns, int(pipeline.feedback.max_ahead_s * 1e9))
                message, use = pipeline.process(frame.image, frame.capture_ns, feedback)
                message = message._replace(send_ns=time.time_ns())
                _send(sender, message, stats)
                stats.add(message, use.outcome)
            elif source.ended:
                break
    finally:
        notifier.stopping()
        pinger.stop()
        source.stop()
        for sock in (sender, receiver):
            if sock is not None:
                sock.close()
        context.term()
        notifier.close()
    final = _counters(stats, source, sender, receiver) if sender is not None else {"frames": 0}
    log.info("sensor %s stopped: %s", sensor_id, final)
    return final


def _send(sender: FrameSender, message: wire.Frame2D, stats: Stats) -> None:
    """Encode and offer one frame; a frame the wire cannot carry is counted and logged, not sent."""
    try:
        payload = wire.encode_frame2d(message)
    except wire.WireError as exc:
        stats.encode_errors += 1
        log.warning("frame %d not sent: %s", message.seq, exc)
        return
    sender.send(payload)


def model_stages(models: Dict[str, Dict[str, Optional[str]]], device: str, score_threshold: float = 0.5,
                 nms_iou: float = 0.4) -> StageFactory:
    """A factory for the real detector and pose stage of the config's `models` section on `device`."""
    def make() -> Tuple[object, object, int]:
        from .detector import Detector
        from .model_spec import DetectorSpec, PoseSpec, SpecError, load_model_spec
        from .posenet import PoseNet
        from .runtime import ModelFiles, open_model

        def load(role, kind):
            entry = models[role]
            if not entry.get("spec") or not (entry.get("cpu") or entry.get("edgetpu")):
                raise SpecError(f"models.{role}: needs `spec` and a model file (`cpu` and/or `edgetpu`); run "
                                "`edgepose models fetch` and paste what it prints under `models:`")
            spec = load_model_spec(entry["spec"])
            if not isinstance(spec, kind):
                raise SpecError(f"models.{role}.spec {entry['spec']}: is not a {role} spec (kind: "
                                f"{'detector' if kind is DetectorSpec else 'pose'} expected); fix the path")
            return open_model(ModelFiles(entry.get("cpu"), entry.get("edgetpu")), device), spec
        # The pose net first: on a co-compiled Edge TPU its parameters stay cached on the chip.
        pose = PoseNet(*load("pose", PoseSpec))
        detector = Detector(*load("detector", DetectorSpec), score_threshold=score_threshold, nms_iou=nms_iou)
        return detector, CropPoseStage(pose), model_set_id([detector.model.path, pose.model.path])
    return make


def sensor_from_config(config: Dict[str, object], source: Optional[str] = None, device: Optional[str] = None,
                       max_frames: Optional[int] = None, pace: bool = True,
                       stages: Optional[StageFactory] = None,
                       stop: Optional[threading.Event] = None,
                       frames: Optional[LatestFrameSource] = None) -> Dict[str, object]:
    """Run the sensor of an effective sensor config; `source`, `device` override camera.source and
    runtime.device; `stages` replaces the real models and `frames` (a started source) the camera: the
    simulator's seams."""
    camera, crop, det = config["camera"], config["crop"], config["detector"]
    heat, feedback, sender = config["heatmap"], config["feedback"], config["sender"]
    sensor_id = config["sensor"]["id"]
    gains = FeedbackGains(alpha=feedback["alpha"], beta=feedback["beta"])

    def pipeline(detector, pose, models_id: int) -> SensorPipeline:
        aspect = getattr(pose, "aspect", None) or crop["aspect"]
        if abs(aspect - crop["aspect"]) > 1e-6:
            log.info("crop aspect %.3f from the pose net's input (config crop.aspect %.3f: another net)",
                     aspect, crop["aspect"])
        tracker = CropTracker(period_s=det["period_s"], aspect=aspect, scale=crop["scale"],
                              keypoint_threshold=crop["keypoint_threshold"], max_persons=crop["max_persons"],
                              suppress_iou=crop["suppress_iou"])
        fusion = FeedbackSettings(max_age_s=feedback["max_age_s"], min_iou=feedback["min_iou"],
                                  sigma_floor_px=feedback["sigma_floor_px"],
                                  sigma_cap_px=feedback["sigma_cap_px"], gains=gains)
        return SensorPipeline(sensor_id, detector, pose, tracker, config_version=config["version"],
                              model_set_id=models_id,
                              heatmap=HeatmapSettings(heat["valid_threshold"], heat["cov_threshold"],
                                                      heat["cov_window"], heat["cov_scale"]),
                              feedback=fusion if feedback["enabled"] else None)

    make_stages = stages or model_stages(config["models"], device or config["runtime"]["device"],
                                         score_threshold=det["score_threshold"], nms_iou=det["nms_iou"])
    if frames is None:
        frames = open_source(source or camera["source"], width=camera["width"], height=camera["height"],
                             fps=camera["fps"], pace=pace)
    return run_sensor(pipeline, make_stages, frames, sender["endpoint"], sndhwm=sender["sndhwm"],
                      linger_ms=sender["linger_ms"],
                      feedback_endpoint=feedback["endpoint"] if feedback["enabled"] else None,
                      sensor_id=sensor_id, log_interval_s=config["logging"]["interval_s"],
                      max_frames=max_frames, stop=stop)
