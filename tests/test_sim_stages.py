"""Simulated stages inside the device's real SensorPipeline (crop tracker, post-processing, feedback fusion)."""
import numpy as np
import pytest
from edgepose.backend.evaluate import jdr_of_detections
from edgepose.backend.metrics import head_size_px
from edgepose.device.crop_tracker import CropTracker
from edgepose.device.pipeline import SensorPipeline
from edgepose.proto import wire
from edgepose.sim.sensor_model import SimulatedPoseNet
from edgepose.sim.stages import SimulatedDetectorStage, SimulatedPoseStage, sim_image

FPS = 30.0


def _ground_truth_feedback(net, frame, capture_ns, sigma_px=4.0):
    """Feedback as a perfect backend would send it: the true pose with a small covariance."""
    view = net.view(frame)
    P = len(view.pixels)
    boxes = np.concatenate([view.pixels.min(axis=1), view.pixels.max(axis=1)], axis=1)
    cov = np.tile([sigma_px ** 2, 0.0, sigma_px ** 2], (P, 17, 1))
    persons = wire.Persons2D(boxes, np.ones(P), np.arange(P), view.pixels, view.in_image.astype(float),
                             cov * view.in_image[..., None])
    return wire.Feedback2D(net.camera.name, capture_ns, capture_ns, 0, persons)


def _run(net, feedback: bool):
    pipeline = SensorPipeline(net.camera.name, SimulatedDetectorStage(net), SimulatedPoseStage(net),
                              CropTracker(period_s=1.0))
    samples, sizes = [], []
    for frame in range(net.frames):
        capture_ns = int(frame * 1e9 / FPS)
        fb = _ground_truth_feedback(net, frame, capture_ns) if feedback else None
        out, use = pipeline.process(sim_image(net, frame), capture_ns, fb)
        assert (out.width, out.height) == net.camera.size
        view = net.view(frame)
        p = out.persons
        samples.append((p.joints, p.conf, view.pixels, view.in_image,
                        head_size_px(net.scene.joints[frame], net.camera)))
        sizes.append(len(p.ids))
    return jdr_of_detections(samples), pipeline, np.array(sizes)


@pytest.fixture(scope="module")
def net():
    return SimulatedPoseNet.from_rig("h36m", 2, seed=8, persons=2, seconds=8.0)


def test_the_real_pipeline_tracks_the_simulated_persons(net):
    rates, pipeline, sizes = _run(net, feedback=False)
    assert 6 <= pipeline.detections <= 20  # about once a second, more when tracks are lost
    assert np.mean(sizes >= 1) > 0.9
    assert rates["matched"] / rates["persons"] > 0.8
    assert 0.7 < rates["average"] < 0.97, rates


def test_good_feedback_raises_the_jdr_most_for_wrists_and_ankles():
    net = SimulatedPoseNet.from_rig("h36m", 0, seed=3, persons=1, seconds=8.0)
    without, _, _ = _run(net, feedback=False)
    with_fb, _, _ = _run(net, feedback=True)
    assert with_fb["average"] > without["average"] + 0.02, (without, with_fb)
    gain = {k: with_fb[k] - without[k] for k in ("hips", "knees", "ankles", "shoulders", "elbows", "wrists")}
    assert sorted(gain, key=gain.get)[-2:] in (["wrists", "ankles"], ["ankles", "wrists"]), gain
