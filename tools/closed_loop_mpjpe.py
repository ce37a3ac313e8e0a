"""Deterministic closed loop in one process: one real SensorPipeline per camera on the simulator's stages and
the backend's Pipeline, on a simulated clock (frame k at k / fps), feedback aimed at the next frame; prints
3D MPJPE per joint class with and without feedback. Unlike `edgepose demo` it does not depend on how fast
the machine is (no processes, no pacing), so two versions of the sensor code compare on equal terms.

Usage: python tools/closed_loop_mpjpe.py [--rig shelf] [--persons 3] [--seconds 10] [--seed 0]
       [--crop '{"prior_weight": 0.0}']
"""
import argparse
import json

import numpy as np
from edgepose.backend.evaluate import evaluate_scene
from edgepose.backend.pipeline import Pipeline
from edgepose.backend.sync import FrameSync
from edgepose.device import app
from edgepose.proto.config_schema import defaults
from edgepose.proto.config_sensor import SENSOR_SCHEMA
from edgepose.sim.demo import SceneSpec, ground_truth
from edgepose.sim.sensor_model import HEATMAP_COV_SCALE
from edgepose.sim.stages import SimulatedDetectorStage, SimulatedPoseStage, sim_image

EPOCH_NS = 1_000_000_000


def closed_loop(spec: SceneSpec, feedback: bool, crop: dict) -> dict:
    """MPJPE per class (mm) of one run, the first second left out (tracks starting)."""
    scene, nets = ground_truth(spec)
    period = int(round(1e9 / spec.fps))
    config = defaults(SENSOR_SCHEMA)
    config["heatmap"]["cov_scale"] = HEATMAP_COV_SCALE
    config["feedback"]["enabled"] = feedback
    config["crop"].update(crop)
    sensors = {}
    for net in nets:
        config["sensor"]["id"] = net.camera.name
        sensors[net.camera.name] = app.pipeline_factory(config)(SimulatedDetectorStage(net), SimulatedPoseStage(net), 0)
    backend = Pipeline([net.camera for net in nets], feedback=feedback)
    sync = FrameSync(list(backend.sensor_ids), max_skew_ns=period // 2, sensor_timeout_ns=1 << 62)
    last, poses = {}, {}
    for k in range(len(scene.joints)):
        now = EPOCH_NS + k * period
        for net in nets:
            frame, _ = sensors[net.camera.name].process(sim_image(net, k), now, last.get(net.camera.name))
            sync.push(frame._replace(send_ns=now), now)
        result = backend.step(sync.pop(now, flush=True), now_ns=now)
        last = dict(result.feedback)
        skeletons = result.skeletons
        if k >= spec.fps and len(skeletons.ids):
            poses[k] = np.where(skeletons.conf[..., None] > 0, skeletons.joints, np.nan)
    return evaluate_scene(poses, scene.joints)["mpjpe_mm"]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--rig", default="shelf")
    parser.add_argument("--persons", type=int, default=3)
    parser.add_argument("--seconds", type=float, default=10.0)
    parser.add_argument("--fps", type=float, default=15.0)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--crop", default="{}", help="crop config keys to override, as JSON")
    args = parser.parse_args()
    spec = SceneSpec(rig=args.rig, persons=args.persons, seconds=args.seconds, fps=args.fps, seed=args.seed)
    for feedback in (False, True):
        mpjpe = closed_loop(spec, feedback, json.loads(args.crop))
        print("%s %d persons seed %d, %s: %s" % (args.rig, args.persons, args.seed,
                                                 "feedback" if feedback else "no feedback",
                                                 ", ".join("%s %.1f" % kv for kv in mpjpe.items())), flush=True)


if __name__ == "__main__":
    main()
