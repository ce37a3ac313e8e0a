"""Memory and threads across in-process pipeline rebuilds (a live config apply), for `edgepose bench rebuild`.

The default sensor config with the fetched models on the CPU: the pipeline is built once, then rebuilt
`count` times by `app.rebuild_pipeline` (what the config agent's apply runs), each pipeline processing one
real frame so that its interpreters have run. Reports the process's resident memory and threads after the
first build and after 1, 10, ... rebuilds, and the Python objects of the stages alive.
"""
import gc
import os
from typing import Dict, Sequence

import cv2

from . import app
from .memory import process_figures
from .runtime import Model, ModelError


def _alive() -> Dict[str, int]:
    """Live instances of the classes a pipeline owns, by class name."""
    from .crop_tracker import CropTracker
    from .detector import Detector
    from .pipeline import SensorPipeline
    from .posenet import PoseNet
    kinds = (Model, Detector, PoseNet, SensorPipeline, CropTracker)
    counts = dict.fromkeys((kind.__name__ for kind in kinds), 0)
    for obj in gc.get_objects():
        for kind in kinds:
            if isinstance(obj, kind):
                counts[kind.__name__] += 1
    return counts


def bench_rebuild(models_dir: str, video: str, count: int = 50,
                  checkpoints: Sequence[int] = (1, 10, 50)) -> Dict[str, object]:
    """Figures after the first build ("0") and after each checkpoint's number of rebuilds (up to `count`)."""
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
    make_stages = app.model_stages(config["models"], "cpu")
    slot = [app.pipeline_factory(config)(*make_stages())]
    slot[0].process(image, 0)
    figures = {"0": dict(process_figures(), **_alive())}
    for rebuild in range(1, count + 1):
        app.rebuild_pipeline(slot, config, make_stages)
        slot[0].process(image, rebuild * 10 ** 8)
        if rebuild in checkpoints or rebuild == count:
            figures[str(rebuild)] = dict(process_figures(), **_alive())
    first, last = figures["1"]["rss_mb"], figures[str(count)]["rss_mb"]
    return {"count": count, "after": figures, "rss_growth_from_1": (last - first) / first}
