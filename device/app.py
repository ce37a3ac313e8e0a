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
from typing import Callable, Dict, List, Optional, Sequence, Tuple

from edgepose.proto import security, wire

from .clock import ClockWatch
from .crop_tracker import CropTracker
from .fanout import FanOutSender
from .feedback_merge import FeedbackSources
from .memory import release_freed_memory
from .pipeline import CropPoseStage, SensorPipeline
from .sdnotify import Notifier, WatchdogPinger
from .settings import feedback_settings, heatmap_settings
from .sources import Frame, LatestFrameSource, open_source
from .zmq_context import ClosingContext

log = logging.getLogger(__name__)

# (detector stage, pose stage, model set id), built inside the inference thread.
StageFactory = Callable[[], Tuple[object, object, int]]
# status figures -> the config agent (device.config_agent.ConfigAgent)
AgentFactory = Callable[[Callable[[], Dict]], object]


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


def _counters(stats: Stats, source: LatestFrameSource, sender: FanOutSender, receiver: Optional[FeedbackSources],
              clock: Optional[ClockWatch], tracker: CropTracker) -> Dict[str, object]:
    """The sensor's running totals for its statistics line (`redetections`: crops that degenerated and asked
    for the detector before its period, since the pipeline was last built)."""
    counters = {
        "frames": stats.frames, "sent": sender.sent, "send_dropped": sender.dropped,
        "redetections": tracker.redetections,
        "encode_errors": stats.encode_errors, "source_dropped": source.dropped,
        "source_invalid": source.invalid,
        "source_losses": source.losses, "source_open_failures": source.open_failures,
        "feedback": dict(stats.feedback), "endpoints": sender.per_endpoint(),
    }
    if receiver is not None:
        counters["feedback"].update(received=receiver.received, superseded=receiver.superseded,
                                    malformed=receiver.malformed, duplicates=receiver.duplicates,
                                    endpoints=receiver.per_endpoint())
    if clock is not None:
        counters.update(unsynced_frames=clock.unsynced_frames, clock_synced=clock.state.synced,
                        clock_offset_ms=clock.state.offset_ms)
    return counters


def run_sensor(pipeline_factory: Callable[[object, object, int], SensorPipeline], make_stages: StageFactory,
               source: LatestFrameSource, sender_endpoints: Sequence[str], sndhwm: int = 4, linger_ms: int = 200,
               feedback_endpoints: Sequence[str] = (), sensor_id: str = "cam1", log_interval_s: float = 5.0,
               max_frames: Optional[int] = None, stop: Optional[threading.Event] = None,
               notifier: Optional[Notifier] = None, stall_s: float = 10.0,
               socket_security: Optional[security.SocketSecurity] = None, backend_key: Optional[bytes] = None,
               agent_factory: Optional[AgentFactory] = None, slot: Optional[list] = None,
               clock: Optional[ClockWatch] = None) -> Dict[str, object]:
    """Run the sensor until the source ends, `max_frames` frames were processed or `stop` is set.

    `make_stages()` builds the detector and pose stages here, in the inference thread; `pipeline_factory`
    wraps them. Every frame goes to each of `sender_endpoints` (`FanOutSender`: a PUSH socket and queue each);
    feedback is read from each of `feedback_endpoints` (none: feedback off) and merged per frame
    (`FeedbackSources`). Each frame's `send_ns` is stamped right before it is offered to the PUSH sockets.
    Returns the final counters (also logged every `log_interval_s`). The started `source` is stopped on the
    way out; sockets close with a bounded linger.
    Under systemd (`notifier`, default from the environment) it reports READY once running, STATUS with
    each statistics line, and pings the watchdog while the loop has gone round within `stall_s` (a lost
    camera is the source's to reopen, not a reason to restart; a hung interpreter is) and frames reach the
    backends (`FanOutSender.flowing`: backends that all refuse the sensor for `stall_s` restart it too).
    `socket_security` and `backend_key` make the PUSH and SUB sockets CURVE clients of the backend (None:
    plain). `agent_factory(status)` builds the config agent (polled every loop; `status()` gives its
    figures); `slot` is the one-element list holding the running pipeline, which the agent may replace.
    The result has "restart": True when an applied config needs a fresh process. `clock` (None: not
    checked) is waited for before the first stamp, re-read with each statistics line (its state and
    offset go into the log and STATUS) and counts the frames stamped while unsynchronised.
    """
    stop = stop or threading.Event()
    notifier = notifier or Notifier()
    context = ClosingContext()
    sender = receiver = None
    stats = Stats()
    heartbeat = [time.monotonic()]
    # Healthy: the loop goes round, and frames reach the backend unless nothing listens there (down on purpose).
    pinger = WatchdogPinger(notifier, lambda: time.monotonic() - heartbeat[0] < stall_s
                            and (sender is None or sender.flowing(stall_s)))
    slot = slot if slot is not None else []
    agent = None
    try:
        # A config that cannot start fails here, before any wait. No local keeps the stages: a rebuild frees them.
        slot[:] = [pipeline_factory(*make_stages())]
        if clock is not None:
            clock.wait_for_sync(notifier.status)
        sender = FanOutSender(sender_endpoints, sndhwm=sndhwm, linger_ms=linger_ms, context=context,
                              socket_security=socket_security, server_key=backend_key)
        if feedback_endpoints:
            receiver = FeedbackSources(feedback_endpoints, sensor_id, context=context,
                                       socket_security=socket_security, server_key=backend_key)
        if agent_factory is not None:
            agent = agent_factory(_status_figures(stats, source, sender))
        pinger.start()
        notifier.ready(f"sensor {sensor_id}: running")
        next_log = time.monotonic() + log_interval_s
        while not stop.is_set() and (max_frames is None or stats.frames < max_frames):
            heartbeat[0] = time.monotonic()
            if agent is not None:
                agent.poll()
                if agent.exit_requested:
                    break
            if heartbeat[0] >= next_log:
                next_log += agent.running["logging"]["interval_s"] if agent is not None else log_interval_s
                figures, counters = stats.report(), _counters(stats, source, sender, receiver, clock, slot[0].tracker)
                clock_text = "" if clock is None else ", " + clock.refresh().describe()
                log.info("sensor %s: %s %s%s", sensor_id, figures, counters, clock_text)
                notifier.status(f"{figures['fps']} fps, sent {counters['sent']}, dropped "
                                f"{counters['send_dropped']}{_by_endpoint(counters)}, source losses "
                                f"{counters['source_losses']}{clock_text}")
            frame = source.get(timeout=0.5)
            if frame is not None:
                taken_ns = time.monotonic_ns()
                if clock is not None:
                    clock.frame_stamped()
                feedback = receiver.poll() if receiver is not None else None
                settings = slot[0].feedback
                if feedback is not None and settings is not None:   # the one aimed at this frame
                    feedback = receiver.for_capture(frame.capture_ns, settings.max_age_s, settings.max_ahead_s,
                                                    settings.duplicate_share)
                message, use = slot[0].process(frame.image, frame.capture_ns, feedback)
                message = outgoing(message, frame, source, taken_ns)
                if _send(sender, message, stats) and agent is not None:
                    agent.frame_sent()
                stats.add(message, use.outcome)
            elif source.ended:
                break
    finally:
        notifier.stopping()
        pinger.stop()
        source.stop()
        for sock in (sender, receiver, agent):
            if sock is not None:
                sock.close()
        context.close()
        notifier.close()
    final = _counters(stats, source, sender, receiver, clock, slot[0].tracker) if sender is not None else {"frames": 0}
    if agent is not None:
        final["restart"] = agent.exit_requested
        final["config_version"] = agent.running["version"]
    log.info("sensor %s stopped: %s", sensor_id, final)
    return final


def _by_endpoint(counters: Dict[str, object]) -> str:
    """The drops of each backend for the STATUS line when there are several (a border camera), else ""."""
    endpoints = counters["endpoints"]
    if len(endpoints) < 2:
        return ""
    return " (%s)" % ", ".join("%s %d" % (endpoint, figures["dropped"]) for endpoint, figures in endpoints.items())


def outgoing(message: wire.Frame2D, frame: Frame, source: LatestFrameSource, taken_ns: int) -> wire.Frame2D:
    """`message` as it is sent: stamped now, with the frame's index when the source is a recording. On media
    time the send time is the capture time plus the monotonic ns since the frame was taken at `taken_ns`
    (the wall clock is no measure against media stamps), and it waited 0 ms since capture."""
    index = frame.index if source.recorded else None
    if not source.media_time:
        return message._replace(send_ns=time.time_ns(), source_index=index)
    return message._replace(send_ns=frame.capture_ns + time.monotonic_ns() - taken_ns,
                            stage_ms=dict(message.stage_ms, capture=0.0), source_index=index)


def _status_figures(stats: Stats, source: LatestFrameSource, sender: FanOutSender) -> Callable[[], Dict]:
    """The SensorStatus figures for the config agent: fps since the last call, drop counters."""
    last = [time.monotonic(), 0]

    def figures() -> Dict[str, object]:
        now = time.monotonic()
        fps = (stats.frames - last[1]) / max(now - last[0], 1e-9)
        last[:] = [now, stats.frames]
        return {"fps": fps, "frames_dropped": source.dropped, "sends_dropped": sender.dropped}
    return figures


def _send(sender: FanOutSender, message: wire.Frame2D, stats: Stats) -> bool:
    """Encode and offer one frame (True when ZeroMQ took it); a frame the wire cannot carry is counted and
    logged, not sent."""
    try:
        payload = wire.encode_frame2d(message)
    except wire.WireError as exc:
        stats.encode_errors += 1
        log.warning("frame %d not sent: %s", message.seq, exc)
        return False
    return sender.send(payload)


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


def pipeline_factory(config: Dict[str, object]) -> Callable[[object, object, int], SensorPipeline]:
    """Wraps a detector and pose stage into the pipeline of an effective sensor config."""
    crop, det, feedback = config["crop"], config["detector"], config["feedback"]

    def pipeline(detector, pose, models_id: int) -> SensorPipeline:
        aspect = getattr(pose, "aspect", None) or crop["aspect"]
        if abs(aspect - crop["aspect"]) > 1e-6:
            log.info("crop aspect %.3f from the pose net's input (config crop.aspect %.3f: another net)",
                     aspect, crop["aspect"])
        tracker = CropTracker(period_s=det["period_s"], aspect=aspect, scale=crop["scale"],
                              keypoint_threshold=crop["keypoint_threshold"], min_joints=crop["min_joints"],
                              max_persons=crop["max_persons"], suppress_iou=crop["suppress_iou"],
                              match_iou=crop["match_iou"], prior_weight=crop["prior_weight"],
                              min_step=crop["min_step"], redetect_conf=crop["redetect_conf"],
                              min_size_px=crop["min_size_px"], rotate=crop["rotate"],
                              redetect_min_interval_s=crop["redetect_min_interval_s"],
                              suppress_oks=crop["suppress_oks"], oks_sigma=crop["oks_sigma"])
        return SensorPipeline(config["sensor"]["id"], detector, pose, tracker, config_version=config["version"],
                              model_set_id=models_id, heatmap=heatmap_settings(config),
                              feedback=feedback_settings(config) if feedback["enabled"] else None)
    return pipeline


def apply_live(pipeline: SensorPipeline, config: Dict[str, object]) -> None:
    """Put the live keys of `config` (config_agent.LIVE_KEYS) into the running pipeline, between frames."""
    det = config["detector"]
    pipeline.config_version = int(config["version"])
    pipeline.heatmap = heatmap_settings(config)
    if pipeline.feedback is not None:
        pipeline.feedback = feedback_settings(config)
    pipeline.tracker.period_ns = int(det["period_s"] * 1e9)
    if hasattr(pipeline.detector, "score_threshold"):
        pipeline.detector.score_threshold, pipeline.detector.nms_iou = det["score_threshold"], det["nms_iou"]
    logging.getLogger().setLevel(config["logging"]["level"])


def rebuild_pipeline(slot: list, config: Dict[str, object], make_stages: StageFactory) -> None:
    """Replace the running pipeline `slot[0]` by one of `config` with new stages (in the inference thread,
    between frames), keeping its message count. The old one runs until the new one is built (a build that
    raises leaves it in place, for the agent's roll-back); then it is dropped and the memory of its
    interpreters handed back to the system (`memory.release_freed_memory`), so that rebuilds do not grow
    the process."""
    detector, pose, models_id = make_stages()
    rebuilt = pipeline_factory(config)(detector, pose, models_id)
    rebuilt.seq = slot[0].seq
    slot[0] = rebuilt
    del detector, pose, rebuilt
    release_freed_memory()


def _stages_of(config: Dict[str, object], device: Optional[str]) -> StageFactory:
    det = config["detector"]
    return model_stages(config["models"], device or config["runtime"]["device"],
                        score_threshold=det["score_threshold"], nms_iou=det["nms_iou"])


def _agent_factory(config: Dict[str, object], config_path: str, slot: list, socket_security, device: Optional[str],
                   stages: Optional[StageFactory]) -> AgentFactory:
    """The config agent of the sensor: live keys go into the running pipeline; models, runtime and crop
    rebuild it in-process (a failure to build raises, so the agent rolls back); keys of what the process
    opens once take effect when systemd restarts it (the agent asks the loop to exit after the ack)."""
    from edgepose.cli.provision import read_status  # the first-boot status, reported to the fleet

    from .config_agent import LIVE_KEYS, ConfigAgent, needs_process_restart

    def apply(new: Dict[str, object], changed: List[str]) -> None:
        if all(key in LIVE_KEYS or needs_process_restart(key) for key in changed):
            apply_live(slot[0], new)  # the rest takes effect when systemd restarts the process
            return
        rebuild_pipeline(slot, new, stages or _stages_of(new, device))
        logging.getLogger().setLevel(new["logging"]["level"])

    fleet_key = security.server_public_key(socket_security, config["security"]["fleet_public_key"],
                                           "security.fleet_public_key")
    with open(config_path, "rb") as handle:
        text = handle.read().decode("utf-8")

    def make(status: Callable[[], Dict]) -> "ConfigAgent":
        return ConfigAgent(config["fleet"]["endpoint"], config_path, config, text, apply, socket_security, fleet_key,
                           status=status, status_interval_s=config["fleet"]["status_interval_s"],
                           health_timeout_s=config["fleet"]["health_timeout_s"], provisioning=read_status)
    return make


def sensor_from_config(config: Dict[str, object], source: Optional[str] = None, device: Optional[str] = None,
                       max_frames: Optional[int] = None, pace: bool = True,
                       stages: Optional[StageFactory] = None,
                       stop: Optional[threading.Event] = None,
                       config_path: Optional[str] = None,
                       frames: Optional[LatestFrameSource] = None,
                       media_start_ns: Optional[int] = None) -> Dict[str, object]:
    """Run the sensor of an effective sensor config; `source`, `device` override camera.source and
    runtime.device; `stages` replaces the real models and `frames` (a started source) the camera: the
    simulator's seams. `media_start_ns` plays a file or folder on the media clock (`sources.MediaClock`:
    every frame, stamped that + its media time, so the detector's period is media time too). With
    `config_path` (the file `config` was read from) and `fleet.endpoint` set, the config agent takes offers
    from the fleet and rewrites that file. Sockets are secured by the `security` section (`edgepose.proto.security`)."""
    camera, sender, feedback = config["camera"], config["sender"], config["feedback"]
    socket_security = security.sensor_security(config)
    backend_key = security.server_public_key(socket_security, config["security"]["backend_public_key"],
                                             "security.backend_public_key")
    slot = []  # type: list
    agent_factory = None
    if config_path is not None and config["fleet"]["endpoint"]:
        agent_factory = _agent_factory(config, config_path, slot, socket_security, device, stages)
    make_stages = stages or _stages_of(config, device)
    if frames is None:
        frames = open_source(source or camera["source"], width=camera["width"], height=camera["height"],
                             fps=camera["fps"], pace=pace, media_start_ns=media_start_ns)
    return run_sensor(pipeline_factory(config), make_stages, frames, endpoints_of(config, "sender"),
                      sndhwm=sender["sndhwm"], linger_ms=sender["linger_ms"],
                      feedback_endpoints=endpoints_of(config, "feedback") if feedback["enabled"] else (),
                      sensor_id=config["sensor"]["id"], log_interval_s=config["logging"]["interval_s"],
                      max_frames=max_frames, stop=stop, socket_security=socket_security, backend_key=backend_key,
                      agent_factory=agent_factory, slot=slot, clock=clock_watch(config, frames))


def endpoints_of(config: Dict[str, object], section: str) -> List[str]:
    """The endpoints the sensor connects to for `section` ("sender" or "feedback"): its `endpoints` list (a
    border camera of a zone split: each zone backend's), else its one `endpoint`."""
    listed = config[section]["endpoints"]
    return list(listed) if listed is not None else [config[section]["endpoint"]]


def clock_watch(config: Dict[str, object], source: LatestFrameSource) -> Optional[ClockWatch]:
    """The clock check of a live camera (None for a recording: its stamps are not this board's clock's)."""
    if source.recorded:
        return None
    return ClockWatch(config["clock"]["wait_sync_s"], config["clock"]["max_offset_ms"])
