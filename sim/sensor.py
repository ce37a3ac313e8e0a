"""A simulated sensor process: the real sensor app (`device.app.sensor_from_config`: crop tracker, detector
cadence, heatmap post-processing, feedback fusion, sender, feedback receiver, sockets) with only the camera,
the detector and the pose net replaced by the simulator.

Every process rebuilds the same world from (rig, camera index, seed, persons, seconds, fps): the scene and
its ground truth are identical in all of them. Frames are paced in real time from `start_ns` (UTC ns):
frame k is captured at ``start_ns + k / fps``, so scene time = capture_ns - start_ns and the feedback
loop's delays are the real ones. A sensor that starts late skips to the current frame, as a camera would.
The start is given (`--start-ns`) or announced in a file once known (`--start-file`, the demo's way).

    python -m edgepose.sim.sensor --config cam1.yaml --rig h36m --camera 0 --seed 0 --persons 2 \\
        --seconds 20 --fps 15 --start-ns 1765600000000000000 [--stats stats.json]
"""
import argparse
import json
import logging
import signal
import sys
import threading
import time
from typing import Callable, Optional, Union

from edgepose.device.app import sensor_from_config
from edgepose.device.sources import Frame, LatestFrameSource
from edgepose.proto.config import ConfigError, load_sensor_config

from .rigs import RIG_NAMES
from .sensor_model import SimulatedPoseNet
from .stages import SimulatedDetectorStage, SimulatedPoseStage, sim_image

log = logging.getLogger(__name__)


class SimulatedCamera:
    """A reader (`device.sources` interface) releasing frame k of `net` at wall time start + k / fps.

    `start` is frame 0's capture time in UTC ns, or a function that returns it once known (None before):
    the demo announces the start only when every process is connected. `clock` (UTC ns) and `sleep` (s)
    are the wall clock's unless given (a test's own clock)."""

    def __init__(self, net: SimulatedPoseNet, start: Union[int, Callable[[], Optional[int]]], fps: float,
                 poll_s: float = 0.01, clock: Callable[[], int] = time.time_ns,
                 sleep: Callable[[float], None] = time.sleep):
        self.net, self.period_ns, self.poll_s = net, 1e9 / fps, poll_s
        self.clock, self.sleep = clock, sleep
        self._start = (lambda: int(start)) if isinstance(start, int) else start
        self.start_ns = None  # type: Optional[int]
        self._next = 0

    def read(self) -> Optional[Frame]:
        """The next frame once its capture time has come (skipping frames already past); None at the end."""
        while self.start_ns is None:
            self.start_ns = self._start()
            if self.start_ns is None:
                self.sleep(self.poll_s)
        behind = int((self.clock() - self.start_ns) // self.period_ns)
        index = max(self._next, behind)
        if index >= self.net.frames:
            return None
        capture_ns = self.start_ns + int(round(index * self.period_ns))
        wait_s = (capture_ns - self.clock()) / 1e9
        if wait_s > 0:
            self.sleep(wait_s)
        self._next = index + 1
        return Frame(sim_image(self.net, index), capture_ns, index)

    def close(self) -> None:
        """Nothing to release."""


def start_from_file(path: str) -> Callable[[], Optional[int]]:
    """A start-time getter for SimulatedCamera: the integer in `path` once the file exists (written whole
    by a rename), else None."""
    def read() -> Optional[int]:
        try:
            with open(path, encoding="ascii") as handle:
                return int(handle.read().strip())
        except FileNotFoundError:
            return None
    return read


def run(config_path: str, rig: str, camera: int, seed: int, persons: int, seconds: float, fps: float,
        start: Union[int, Callable[[], Optional[int]]], stop: Optional[threading.Event] = None) -> dict:
    """Run one simulated sensor until the scene ends or `stop` is set; returns the sensor's counters."""
    config = load_sensor_config(config_path)
    net = SimulatedPoseNet.from_rig(rig, camera, seed, persons=persons, seconds=seconds, fps=fps)
    if net.camera.name != config["sensor"]["id"]:
        raise ConfigError(f"{config_path}: sensor.id {config['sensor']['id']!r} is not camera {camera} of rig "
                          f"{rig!r} ({net.camera.name!r}): use that id")
    det = config["detector"]

    def stages():
        detector = SimulatedDetectorStage(net, score_threshold=det["score_threshold"], nms_iou=det["nms_iou"])
        return detector, SimulatedPoseStage(net), 0

    frames = LatestFrameSource(lambda: SimulatedCamera(net, start, fps), live=False,
                               name=f"simulated {net.camera.name}").start()
    return sensor_from_config(config, stages=stages, stop=stop, frames=frames)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m edgepose.sim.sensor", description=__doc__.split("\n\n")[0])
    parser.add_argument("--config", required=True, help="sensor YAML (endpoints, feedback gains, ...)")
    parser.add_argument("--rig", choices=RIG_NAMES, default="h36m", help="camera rig (default h36m)")
    parser.add_argument("--camera", type=int, default=0, help="camera index in the rig (default 0)")
    parser.add_argument("--seed", type=int, default=0, help="scene seed (default 0)")
    parser.add_argument("--persons", type=int, default=2, help="persons in the scene (default 2)")
    parser.add_argument("--seconds", type=float, default=20.0, help="scene length (default 20)")
    parser.add_argument("--fps", type=float, default=15.0, help="camera frame rate (default 15)")
    start = parser.add_mutually_exclusive_group(required=True)
    start.add_argument("--start-ns", type=int, help="UTC ns of frame 0's capture")
    start.add_argument("--start-file", help="wait for this file, then read frame 0's capture time (UTC ns) from it")
    parser.add_argument("--stats", help="write the final counters as JSON to this file")
    parser.add_argument("--log-level", default="WARNING", choices=["DEBUG", "INFO", "WARNING", "ERROR"])
    args = parser.parse_args(argv)
    logging.basicConfig(level=args.log_level, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    stop = threading.Event()
    for signum in (signal.SIGINT, signal.SIGTERM):
        signal.signal(signum, lambda *_: stop.set())
    try:
        counters = run(args.config, args.rig, args.camera, args.seed, args.persons, args.seconds, args.fps,
                       args.start_ns if args.start_file is None else start_from_file(args.start_file), stop=stop)
    except (ConfigError, ValueError) as exc:
        print(f"simulated sensor: error: {exc}", file=sys.stderr)
        return 2
    if args.stats:
        with open(args.stats, "w", encoding="utf-8") as handle:
            json.dump(counters, handle)
    return 0


if __name__ == "__main__":
    sys.exit(main())
