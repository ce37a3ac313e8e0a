"""Simulated stages inside the device's real SensorPipeline (crop tracker, post-processing, feedback fusion)."""
import numpy as np
import pytest
from edgepose.backend.evaluate import jdr_of_detections
from edgepose.backend.metrics import head_size_px
from edgepose.device.crop_tracker import CropTracker
from edgepose.device.pipeline import SensorPipeline
from edgepose.device.settings import default_feedback_settings, default_heatmap_settings
from edgepose.proto import wire
from edgepose.sim.sensor_model import HEATMAP_COV_SCALE, SimulatedPoseNet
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
                              CropTracker(period_s=1.0), feedback=default_feedback_settings())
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


def _readout_frames(net, feedback):
    """One person's Persons2D over 60 frames, with prediction-sized (25 px) feedback or without."""
    pipeline = SensorPipeline(net.camera.name, SimulatedDetectorStage(net), SimulatedPoseStage(net),
                              CropTracker(period_s=1.0), heatmap=default_heatmap_settings()._replace(cov_scale=HEATMAP_COV_SCALE),
                              feedback=default_feedback_settings())
    out = []
    for frame in range(60):
        capture_ns = int(frame * 1e9 / 15.0)
        fb = _ground_truth_feedback(net, frame, capture_ns, sigma_px=25.0) if feedback else None
        message, use = pipeline.process(sim_image(net, frame), capture_ns, fb)
        assert use.outcome == ("used" if feedback else "none") or len(message.persons.ids) == 0
        out.append(message.persons)
    return out


def test_feedback_keeps_the_detections_confidence_spread_and_covariance_scale():
    """Fused heatmaps are read against the detection: confidences keep telling joints apart, and the
    covariances are the detection's, not the feedback's blob."""
    net = SimulatedPoseNet.from_rig("h36m", 1, seed=3, persons=1, seconds=5.0, fps=15.0)
    pairs = [(a, b) for a, b in zip(_readout_frames(net, False), _readout_frames(net, True)) if len(a.ids) == len(b.ids) == 1]
    assert len(pairs) > 40
    plain, fused = zip(*pairs)
    conf_plain = np.concatenate([p.conf for p in plain])
    conf_fused = np.concatenate([p.conf for p in fused])
    # Read from the fused map itself, nearly every joint would have confidence 1 (eq. 5's peak ~ 14x).
    seen = (conf_plain > 0) & (conf_fused > 0)
    assert np.mean(conf_fused[seen] >= 0.999) < 0.2
    # The detection's own value raised by the feedback's share (feedback.conf_share, 0.5) of what is left to
    # 1 at most (the peak moves a little); apart where the feedback moved a misplaced peak onto the joint's
    # faint true blob, which then reads as a joint the feedback put in.
    raise_ = conf_fused[seen] - conf_plain[seen]
    assert np.median(raise_) > 0.0
    assert abs(np.median(raise_ / (1.0 - conf_plain[seen])) - 0.5) < 0.05
    assert np.corrcoef(conf_plain[seen], conf_fused[seen])[0, 1] > 0.5
    # The covariance is the detection's (about the fused peak), not the 25 px feedback blob's.
    sigma_plain = np.sqrt(np.concatenate([p.cov for p in plain])[..., [0, 2]].mean(-1))[seen]
    sigma_fused = np.sqrt(np.concatenate([p.cov for p in fused])[..., [0, 2]].mean(-1))[seen]
    assert np.median(sigma_fused) < 1.5 * np.median(sigma_plain) < 15.0
    # Joints the detector missed but the feedback supports are put in (the paper's JDR gain).
    assert np.sum(conf_fused > 0) > np.sum(conf_plain > 0)
