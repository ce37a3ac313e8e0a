"""The closed loop in simulated time, in one process: the same sensor pipelines (`device.app.pipeline_factory`
on the demo's sensor configs, simulated camera and nets) and the same backend `Pipeline` (the demo's backend
config) as `demo.run_closed_loop`, exchanging the same encoded Frame2D and Feedback2D, but on a clock that
advances by the scene's frame period instead of the wall clock.

Frame k of every camera is captured at start + k / fps and processed whatever the machine's load, so a run
is deterministic (the same seed gives the same figures to the bit) and no sensor falls behind. The loop's
delays are modelled, not measured: a Frame2D reaches the backend `sensor_latency_s` after its capture, the
backend steps its frame set `backend_latency_s` later and the feedback reaches the sensors at once; a sensor
uses the feedback that arrived before its frame's capture, as a live one does (`FeedbackReceiver`'s choice
among the few newest). The defaults add up to the median capture -> feedback latency of live h36m runs
(28 ms, docs/evaluation.md); any total below a frame period less the sensor's `feedback.max_ahead_s` gives the
same run once the backend has learnt the delay (the feedback of frame k's set is there for frame k + 1).
"""
from collections import deque
from typing import Callable, Deque, Dict, List, Optional, Tuple

from edgepose.backend.pipeline import pipeline_from_config
from edgepose.backend.sync import FrameSync
from edgepose.device.app import pipeline_factory
from edgepose.device.feedback_receiver import feedback_for_capture
from edgepose.proto.calibration import load_calibration
from edgepose.proto.config import load_backend_config, load_sensor_config
from edgepose.proto.wire import (
    Feedback2D,
    decode_feedback2d,
    decode_frame2d,
    encode_feedback2d_many,
    encode_frame2d,
    encode_skeletons3d,
)

from .demo import LoopOptions, RunRecord, SceneSpec, ground_truth, write_configs
from .stages import SimulatedDetectorStage, SimulatedPoseStage, sim_image

# Frame 0's capture time in simulated runs (any fixed UTC ns: the figures depend only on differences).
START_NS = 1_700_000_000_000_000_000
# Modelled delays of the loop (s): capture -> Frame2D at the backend, and -> the backend's step of its set.
SENSOR_LATENCY_S = 0.020
BACKEND_LATENCY_S = 0.008
FEEDBACK_KEEP = 4   # the sensor's FeedbackReceiver keeps this many newest messages


def _sensor_pipelines(sensor_configs: Dict[str, str], nets) -> Dict[str, Tuple[object, Optional[float]]]:
    """Per sensor id: its SensorPipeline (the live factory on its config) and the feedback's max_ahead_s."""
    pipelines = {}
    for net, (sensor_id, path) in zip(nets, sensor_configs.items()):
        config = load_sensor_config(path)
        det = config["detector"]
        detector = SimulatedDetectorStage(net, score_threshold=det["score_threshold"], nms_iou=det["nms_iou"])
        pipeline = pipeline_factory(config)(detector, SimulatedPoseStage(net), 0)
        ahead = None if pipeline.feedback is None else pipeline.feedback.max_ahead_s
        pipelines[sensor_id] = (pipeline, ahead)
    return pipelines


def run_lockstep(spec: SceneSpec, options: LoopOptions, workdir: str,
                 progress: Optional[Callable[[float], None]] = None, sensor_latency_s: float = SENSOR_LATENCY_S,
                 backend_latency_s: float = BACKEND_LATENCY_S) -> RunRecord:
    """One closed-loop run in simulated time (see the module's docstring), recorded as `run_closed_loop`
    records a live one: what was on the wire with its (simulated) receive time, and the sensors' counters."""
    if not (sensor_latency_s >= 0 and backend_latency_s >= 0):
        raise ValueError("latencies %r, %r: expected >= 0 s" % (sensor_latency_s, backend_latency_s))
    scene, nets = ground_truth(spec)
    backend_path, sensor_configs = write_configs(workdir, spec, options, {"frames": 1, "feedback": 2,
                                                                          "skeletons": 3, "tap": 4})
    backend_config = load_backend_config(backend_path)
    cameras = load_calibration(backend_config["calibration"])
    backend = pipeline_from_config(cameras, backend_config)
    sync = FrameSync([c.name for c in cameras], max_skew_ns=int(backend_config["sync"]["max_skew_s"] * 1e9),
                     max_wait_ns=int(backend_config["sync"]["max_wait_s"] * 1e9),
                     sensor_timeout_ns=int(backend_config["sync"]["sensor_timeout_s"] * 1e9),
                     sizes={c.name: c.size for c in cameras})
    sensors = _sensor_pipelines(sensor_configs, nets)
    period_ns = 1e9 / spec.fps
    to_backend_ns, step_ns = int(sensor_latency_s * 1e9), int((sensor_latency_s + backend_latency_s) * 1e9)
    # Feedback on its way: (arrival ns, sensor id, payload), in arrival order; what each sensor has received.
    in_flight: Deque[Tuple[int, str, bytes]] = deque()
    received: Dict[str, Deque[Feedback2D]] = {sid: deque(maxlen=FEEDBACK_KEEP) for sid in sensors}
    frames: List[Tuple[int, bytes]] = []
    feedback_log: List[Tuple[int, bytes]] = []
    skeletons: List[Tuple[int, bytes]] = []
    counters = {sid: {"frames": 0, "feedback_used": 0} for sid in sensors}
    for k in range(len(scene.joints)):
        capture_ns = START_NS + int(round(k * period_ns))
        while in_flight and in_flight[0][0] <= capture_ns:
            _, sid, payload = in_flight.popleft()
            received[sid].append(decode_feedback2d(payload))
        for net, (sid, (pipeline, ahead)) in zip(nets, sensors.items()):
            chosen = None
            if ahead is not None and received[sid]:
                chosen = feedback_for_capture(received[sid], capture_ns, int(ahead * 1e9))
            message, use = pipeline.process(sim_image(net, k), capture_ns, chosen)
            payload = encode_frame2d(message._replace(send_ns=capture_ns + to_backend_ns))
            frames.append((capture_ns + to_backend_ns, payload))
            sync.push(decode_frame2d(payload), capture_ns + to_backend_ns)
            counters[sid]["frames"] += 1
            counters[sid]["feedback_used"] += use.age_ns is not None
        now = capture_ns + step_ns
        frame_set = sync.pop(now, flush=True)
        while frame_set is not None:
            result = backend.step(frame_set, now_ns=now)
            skeletons.append((now, encode_skeletons3d(result.skeletons)))
            for sid, payload in zip(result.feedback, encode_feedback2d_many(list(result.feedback.values()))):
                in_flight.append((now, sid, payload))
                feedback_log.append((now, payload))
            frame_set = sync.pop(now, flush=True)
        if progress is not None:
            progress((k + 1) / len(scene.joints))
    return RunRecord(spec, options, START_NS, frames, feedback_log, skeletons, counters)
