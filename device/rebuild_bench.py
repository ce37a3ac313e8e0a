"""Memory and threads across in-process pipeline rebuilds (a live config apply), for `edgepose bench rebuild`.

The real sensor loop (`app.run_sensor`: source thread, sender socket, watchdog) with the default sensor config
and the fetched models on the CPU, over one real frame played again and again; in the place of the config
agent a driver that rebuilds the pipeline on every poll with `app.rebuild_pipeline` (what the agent's apply
runs for a crop or model change), so every pipeline runs one frame. Reports the process's resident memory,
threads (native ones included) and the stage objects alive after the first build and after 1, 10, ...
rebuilds.
"""
import gc
import os
import shutil
import socket
import tempfile
from typing import Dict, List, Sequence

import cv2

from . import app
from .memory import process_figures
from .runtime import ModelError
from .sources import open_source


def alive() -> Dict[str, int]:
    """Live instances of the classes a pipeline owns, by class name (Interpreter: TFLite's, any module's)."""
    from .crop_tracker import CropTracker
    from .detector import Detector
    from .pipeline import SensorPipeline
    from .posenet import PoseNet
    from .runtime import Model
    kinds = (Model, Detector, PoseNet, SensorPipeline, CropTracker)
    counts = dict.fromkeys([kind.__name__ for kind in kinds] + ["Interpreter"], 0)
    for obj in gc.get_objects():
        if type(obj).__name__ == "Interpreter":
            counts["Interpreter"] += 1
        for kind in kinds:
            if isinstance(obj, kind):
                counts[kind.__name__] += 1
    return counts


class _RebuildDriver:
    """Stands in for the config agent in the sensor loop: at poll p (p frames processed, p - 1 rebuilds done,
    the newest pipeline has run one frame) it records the figures of p - 1 rebuilds when asked for, then
    rebuilds while fewer than `count` rebuilds are done."""

    exit_requested = False

    def __init__(self, slot: List, config: Dict[str, object], make_stages: app.StageFactory, count: int,
                 checkpoints: Sequence[int]):
        self.slot, self.config, self.make_stages, self.count = slot, config, make_stages, count
        self.checkpoints = set(checkpoints) | {0, count}
        self.running = {"logging": config["logging"], "version": config["version"]}
        self.polls = 0
        self.figures = {}  # type: Dict[str, Dict[str, float]]

    def poll(self) -> None:
        done = self.polls - 1
        if done in self.checkpoints:
            self.figures[str(done)] = dict(process_figures(), **alive())
        if 0 <= done < self.count:
            app.rebuild_pipeline(self.slot, self.config, self.make_stages)
        self.polls += 1

    def frame_sent(self) -> None:
        """Nothing to prove: no fleet."""

    def close(self) -> None:
        """Nothing to close."""


def _free_port() -> int:
    probe = socket.socket()
    probe.bind(("127.0.0.1", 0))
    port = probe.getsockname()[1]
    probe.close()
    return port


def bench_rebuild(models_dir: str, video: str, count: int = 50,
                  checkpoints: Sequence[int] = (1, 10, 50)) -> Dict[str, object]:
    """Figures after the first build ("0") and after each checkpoint's number of rebuilds (and `count`)."""
    from edgepose.proto.config_schema import defaults
    from edgepose.proto.config_sensor import SENSOR_SCHEMA
    config = defaults(SENSOR_SCHEMA)
    config["models"] = {role: {"spec": os.path.join(models_dir, name + ".spec.yaml"),
                               "cpu": os.path.join(models_dir, name + ".tflite"), "edgetpu": None}
                        for role, name in (("detector", "pose_detection"), ("pose", "pose_landmark_full"))}
    capture = cv2.VideoCapture(video)
    capture.set(cv2.CAP_PROP_POS_FRAMES, 530)  # vtest.avi: pedestrians near the camera
    ok, image = capture.read()
    capture.release()
    if not ok:
        raise ModelError("cannot read a frame of the benchmark video %s: run tools/fetch-test-media.sh" % video)
    folder = tempfile.mkdtemp(prefix="edgepose-rebuild-")
    try:
        for index in range(count + 8):  # more than the loop takes: the source thread lives throughout
            cv2.imwrite(os.path.join(folder, "frame_%05d.png" % index), image)
        make_stages = app.model_stages(config["models"], "cpu")
        slot = []  # type: List
        drivers = []  # type: List[_RebuildDriver]

        def driver(status) -> _RebuildDriver:
            drivers.append(_RebuildDriver(slot, config, make_stages, count, checkpoints))
            return drivers[-1]
        final = app.run_sensor(app.pipeline_factory(config), make_stages, open_source(folder, pace=False),
                               ["tcp://127.0.0.1:%d" % _free_port()], linger_ms=0, log_interval_s=3600.0,
                               agent_factory=driver, slot=slot, max_frames=count + 2)
    finally:
        shutil.rmtree(folder, ignore_errors=True)
    figures = drivers[0].figures
    first, last = figures["1"]["rss_mb"], figures[str(count)]["rss_mb"]
    return {"count": count, "frames": final["frames"], "after": figures, "rss_growth_from_1": (last - first) / first}
