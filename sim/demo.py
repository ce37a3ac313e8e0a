"""The closed loop on loopback: the backend (`edgepose backend run`) and one simulated sensor process per
camera (`python -m edgepose.sim.sensor`), recorded from the outside.

The demo process sits on the wire and changes nothing: sensors push to its tap, which forwards every Frame2D
unchanged to the backend's PULL and keeps a copy with its size; it subscribes to the backend's Skeletons3D
and to every sensor's Feedback2D topic (on the same loopback PUB the sensors read, so the receive time is
theirs to within the poll). Everything is kept as received (bytes + receive time) for `demo_report`.
Frame 0's capture time is announced (a file the sensors wait for) only once every process is connected, so
a slow start-up on a busy machine costs time, not frames.
"""
import json
import os
import signal
import socket
import subprocess
import sys
import time
from dataclasses import asdict, dataclass
from typing import Callable, Dict, List, NamedTuple, Optional, Tuple

import numpy as np
import zmq
from edgepose.backend.pipeline import Pipeline
from edgepose.backend.warmup import warm_up
from edgepose.proto import yaml_text
from edgepose.proto.calibration import save_calibration
from edgepose.proto.topics import MAX_MESSAGE_BYTES, SKELETONS_TOPIC
from zmq.utils.monitor import recv_monitor_message

from .rigs import make_rig
from .scene import Scene, simulate
from .sensor_model import HEATMAP_COV_SCALE, SimulatedPoseNet

# Frame 0 is this long after every process is connected; processes get this long to connect.
START_MARGIN_S = 0.5
STARTUP_TIMEOUT_S = 60.0


class DemoError(RuntimeError):
    """A process of the closed loop failed; the message names it and ends with its log."""


@dataclass(frozen=True)
class SceneSpec:
    """What every process rebuilds the same world from."""

    rig: str = "h36m"
    persons: int = 2
    seconds: float = 20.0
    fps: float = 15.0
    seed: int = 0


@dataclass(frozen=True)
class LoopOptions:
    """One closed-loop run's switches: feedback on/off and its gains (paper eq. 5), and the skeleton model."""

    feedback: bool = True
    alpha: float = 0.056
    beta: float = 0.876
    skeleton_model: bool = True


class RunRecord(NamedTuple):
    """What one run put on the wire, as (receive ns, payload bytes) lists, and the sensors' final counters."""

    spec: SceneSpec
    options: LoopOptions
    start_ns: int
    frames: List[Tuple[int, bytes]]
    feedback: List[Tuple[int, bytes]]
    skeletons: List[Tuple[int, bytes]]
    sensor_stats: Dict[str, dict]


FLOOR_PER_PERSON_M2 = 2.0   # room to walk without the simulated persons walking through each other


def check_scene(spec: SceneSpec) -> None:
    """Refuse a scene the rig's floor cannot hold, before anything starts."""
    try:
        area = make_rig(spec.rig).area
    except ValueError as error:
        raise DemoError(str(error))
    check_floor(spec.persons, "the %s rig's floor" % spec.rig, area)


def check_floor(persons: int, floor: str, area) -> None:
    """DemoError unless `area` (x0, y0, x1, y1) gives each of `persons` FLOOR_PER_PERSON_M2: the simulator packs
    more against the walls, where persons clipped to one place make its ground truth NaN."""
    x0, y0, x1, y1 = area
    most = max(1, int((x1 - x0) * (y1 - y0) / FLOOR_PER_PERSON_M2))
    if persons > most:
        raise DemoError("--persons %d: %s (%.0f x %.0f m) holds at most %d walking persons (%.0f m^2 each): "
                        "use fewer, or a larger area" % (persons, floor, x1 - x0, y1 - y0, most, FLOOR_PER_PERSON_M2))


def ground_truth(spec: SceneSpec) -> Tuple[Scene, List[SimulatedPoseNet]]:
    """The scene and one simulated camera per rig camera, exactly as the sensor processes build them."""
    check_scene(spec)
    rig = make_rig(spec.rig)
    scene = simulate(rig.area, persons=spec.persons, seconds=spec.seconds, fps=spec.fps, seed=spec.seed)
    return scene, [SimulatedPoseNet(cam, scene, i, spec.seed) for i, cam in enumerate(rig.cameras)]


def free_ports(count: int) -> List[int]:
    """`count` distinct TCP ports free on 127.0.0.1 right now (the OS picks them)."""
    sockets = [socket.socket() for _ in range(count)]
    try:
        for s in sockets:
            s.bind(("127.0.0.1", 0))
        return [s.getsockname()[1] for s in sockets]
    finally:
        for s in sockets:
            s.close()


def _write_yaml(path: str, data: dict) -> str:
    with open(path, "w", encoding="utf-8") as handle:
        yaml_text.dump(data, handle)
    return path


def write_configs(workdir: str, spec: SceneSpec, options: LoopOptions, ports: Dict[str, int]
                  ) -> Tuple[str, Dict[str, str]]:
    """The rig calibration, a backend config and one sensor config per camera in `workdir`; returns the
    backend config's path and {sensor id: sensor config path}."""
    os.makedirs(workdir, exist_ok=True)
    rig = make_rig(spec.rig)
    calibration = os.path.join(workdir, "calibration.yaml")
    save_calibration(calibration, rig.cameras.cameras)
    url = "tcp://127.0.0.1:%d"
    backend = _write_yaml(os.path.join(workdir, "backend.yaml"), {
        "calibration": calibration,
        "endpoints": {"frames": url % ports["frames"], "feedback": url % ports["feedback"],
                      "skeletons": url % ports["skeletons"]},
        # The simulated cameras are synchronised: a set holds one capture time (half a frame period of slack).
        "sync": {"max_skew_s": 0.5 / spec.fps},
        "skeleton_model": {"enabled": options.skeleton_model},
        "feedback": {"enabled": options.feedback},
        "logging": {"level": "WARNING"},
        "security": {"mode": "plain"},
    })
    sensors = {}
    for camera in rig.cameras:
        width, height = camera.size
        sensors[camera.name] = _write_yaml(os.path.join(workdir, camera.name + ".yaml"), {
            "sensor": {"id": camera.name},
            "camera": {"source": "simulated", "width": int(width), "height": int(height),
                       "fps": int(round(spec.fps))},
            "heatmap": {"cov_scale": HEATMAP_COV_SCALE},
            "feedback": {"enabled": options.feedback, "endpoint": url % ports["feedback"],
                         "alpha": options.alpha, "beta": options.beta},
            "sender": {"endpoint": url % ports["tap"]},
            "logging": {"level": "WARNING", "interval_s": 60.0},
            "security": {"mode": "plain"},
            "clock": {"wait_sync_s": 0},   # every simulated sensor stamps by this one machine's clock
        })
    return backend, sensors


class _Wire:
    """The demo's sockets: the tap (PULL from sensors -> PUSH to the backend) and the two SUBs."""

    def __init__(self, ports: Dict[str, int]):
        self.context = zmq.Context()
        url = "tcp://127.0.0.1:%d"
        self.tap = self._socket(zmq.PULL, {zmq.MAXMSGSIZE: MAX_MESSAGE_BYTES})
        self.tap.bind(url % ports["tap"])
        self.forward = self._socket(zmq.PUSH, {zmq.SNDHWM: 16})
        self.forward.connect(url % ports["frames"])
        self.skeletons = self._socket(zmq.SUB, {zmq.MAXMSGSIZE: MAX_MESSAGE_BYTES, zmq.SUBSCRIBE: SKELETONS_TOPIC})
        self.skeletons.connect(url % ports["skeletons"])
        self.feedback = self._socket(zmq.SUB, {zmq.MAXMSGSIZE: MAX_MESSAGE_BYTES, zmq.SUBSCRIBE: b"fb/"})
        self.feedback.connect(url % ports["feedback"])
        # Connection events tell when every process is up: sensors accepted on the tap, the backend reached.
        self._monitors = {"sensors": self.tap.get_monitor_socket(zmq.EVENT_ACCEPTED),
                          "backend": self.forward.get_monitor_socket(zmq.EVENT_CONNECTED),
                          "skeletons": self.skeletons.get_monitor_socket(zmq.EVENT_CONNECTED),
                          "feedback": self.feedback.get_monitor_socket(zmq.EVENT_CONNECTED)}
        self.connections = dict.fromkeys(self._monitors, 0)
        self.poller = zmq.Poller()
        for sock in (self.tap, self.skeletons, self.feedback):
            self.poller.register(sock, zmq.POLLIN)
        self.frames, self.feedback_log, self.skeleton_log = [], [], []

    def _socket(self, kind: int, options: Dict[int, object]) -> zmq.Socket:
        sock = self.context.socket(kind)
        sock.setsockopt(zmq.LINGER, 0)
        for option, value in options.items():
            sock.setsockopt(option, value)
        return sock

    def pump(self, timeout_ms: int) -> None:
        """Forward and record whatever arrives within `timeout_ms`."""
        ready = dict(self.poller.poll(timeout_ms))
        now = time.time_ns()
        while self.tap in ready:
            try:
                payload = self.tap.recv(zmq.NOBLOCK)
            except zmq.Again:
                break
            self.frames.append((now, payload))
            try:
                self.forward.send(payload, zmq.NOBLOCK)
            except zmq.Again:
                pass  # the backend is not there yet (or is slow): a PUSH with a full queue drops, as a sensor's
        for sock, log in ((self.skeletons, self.skeleton_log), (self.feedback, self.feedback_log)):
            while sock in ready:
                try:
                    parts = sock.recv_multipart(zmq.NOBLOCK)
                except zmq.Again:
                    break
                if len(parts) == 2:
                    log.append((now, parts[1]))

    def ready(self, sensors: int) -> bool:
        """Whether `sensors` sensors have connected to the tap and the demo reached the backend's sockets."""
        for name, monitor in self._monitors.items():
            while monitor.poll(0):
                recv_monitor_message(monitor)
                self.connections[name] += 1
        return self.connections["sensors"] >= sensors and all(self.connections.values())

    def close(self) -> None:
        for sock in (self.tap, self.forward, self.skeletons, self.feedback):
            sock.disable_monitor()
        for monitor in self._monitors.values():
            monitor.close(0)
        for sock in (self.tap, self.forward, self.skeletons, self.feedback):
            sock.close(0)
        self.context.term()


def _tail(path: str, lines: int = 15) -> str:
    try:
        with open(path, encoding="utf-8", errors="replace") as handle:
            return "".join(handle.readlines()[-lines:])
    except OSError:
        return "(no log)"


def _stop(process: subprocess.Popen, timeout_s: float = 5.0) -> None:
    """SIGINT (a clean stop), then SIGKILL after `timeout_s`."""
    if process.poll() is None:
        process.send_signal(signal.SIGINT)
        try:
            process.wait(timeout_s)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait()


def run_closed_loop(spec: SceneSpec, options: LoopOptions, workdir: str,
                    progress: Optional[Callable[[float], None]] = None) -> RunRecord:
    """Start the backend and the sensors, announce frame 0's time once all are connected, record the run
    until the scene ends, and stop everything cleanly.

    `progress(fraction)` is called while it runs. Raises DemoError if a process fails or does not start.
    The backend's kernels are compiled here first (cached on disk), so that on a fresh install the backend
    process loads them instead of compiling past the start-up timeout."""
    warm_up(Pipeline, 2)
    ports = dict(zip(("frames", "feedback", "skeletons", "tap"), free_ports(4)))
    backend_config, sensor_configs = write_configs(workdir, spec, options, ports)
    start_file = os.path.join(workdir, "start_ns")
    if os.path.exists(start_file):
        os.remove(start_file)  # a previous run's start would end the new sensors at once
    wire = _Wire(ports)
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    logs = {}

    def launch(name: str, argv: List[str]) -> subprocess.Popen:
        logs[name] = os.path.join(workdir, name + ".log")
        with open(logs[name], "w") as log_file:
            return subprocess.Popen(argv, stdout=log_file, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                    env=env)

    def check(names) -> None:
        for name in names:
            code = processes[name].poll()
            if code is not None and (name == "backend" or code != 0):
                raise DemoError("%s exited early (code %d):\n%s" % (name, code, _tail(logs[name])))

    processes: Dict[str, subprocess.Popen] = {}
    try:
        processes["backend"] = launch("backend", [sys.executable, "-m", "edgepose.cli", "--log-level", "WARNING",
                                                  "backend", "run", "--config", backend_config])
        for index, (sensor_id, path) in enumerate(sensor_configs.items()):
            processes[sensor_id] = launch(sensor_id, [
                sys.executable, "-m", "edgepose.sim.sensor", "--config", path, "--rig", spec.rig,
                "--camera", str(index), "--seed", str(spec.seed), "--persons", str(spec.persons),
                "--seconds", str(spec.seconds), "--fps", str(spec.fps), "--start-file", start_file,
                "--stats", os.path.join(workdir, sensor_id + ".stats.json")])
        deadline = time.monotonic() + STARTUP_TIMEOUT_S
        while not wire.ready(len(sensor_configs)):
            check(processes)
            if time.monotonic() > deadline:
                raise DemoError("the processes did not connect within %.0f s (connections %s); logs in %s"
                                % (STARTUP_TIMEOUT_S, wire.connections, workdir))
            time.sleep(0.02)
        start_ns = time.time_ns() + int(START_MARGIN_S * 1e9)
        with open(start_file + ".tmp", "w", encoding="ascii") as handle:
            handle.write(str(start_ns))
        os.replace(start_file + ".tmp", start_file)
        end_ns = start_ns + int(spec.seconds * 1e9)
        total_ns = end_ns - time.time_ns()
        sensors = [name for name in processes if name != "backend"]
        while any(processes[n].poll() is None for n in sensors) and time.time_ns() < end_ns + int(10e9):
            wire.pump(20)
            check(processes)
            if progress is not None:
                progress(min(1.0, 1.0 - (end_ns - time.time_ns()) / total_ns))
        drain_until = time.time_ns() + int(0.5e9)  # the last frame sets still on their way
        while time.time_ns() < drain_until:
            wire.pump(20)
        check(sensors)
    finally:
        for process in processes.values():
            _stop(process)
        wire.close()
    stats = {}
    for sensor_id in sensor_configs:
        with open(os.path.join(workdir, sensor_id + ".stats.json"), encoding="utf-8") as handle:
            stats[sensor_id] = json.load(handle)
    if progress is not None:
        progress(1.0)
    return RunRecord(spec, options, start_ns, wire.frames, wire.feedback_log, wire.skeleton_log, stats)


def spec_dict(spec: SceneSpec, options: LoopOptions) -> Dict[str, object]:
    """The settings of a run, JSON-ready."""
    return dict(asdict(spec), **asdict(options))


def frame_index(capture_ns: np.ndarray, start_ns: int, fps: float) -> np.ndarray:
    """Scene frame of capture times: frame k is captured at start_ns + k / fps."""
    return np.rint((np.asarray(capture_ns, dtype=np.float64) - start_ns) * fps / 1e9).astype(np.int64)
