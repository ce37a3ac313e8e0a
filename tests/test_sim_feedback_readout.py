"""The device pipeline reads feedback-fused heatmaps against the detection (simulated net, real pipeline):
confidences keep telling views apart, and the covariances are the detection's, not the feedback's blob."""
import numpy as np
from edgepose.device.crop_tracker import CropTracker
from edgepose.device.pipeline import HeatmapSettings, SensorPipeline
from edgepose.proto import wire
from edgepose.sim.sensor_model import HEATMAP_COV_SCALE, SimulatedPoseNet
from edgepose.sim.stages import SimulatedDetectorStage, SimulatedPoseStage, sim_image

FPS = 15.0


def _wide_feedback(net, frame, capture_ns, sigma_px=25.0):
    """The true pose with a prediction-sized covariance (what the backend sends, sigma ~ 25 px)."""
    view = net.view(frame)
    P = len(view.pixels)
    boxes = np.concatenate([view.pixels.min(axis=1), view.pixels.max(axis=1)], axis=1)
    cov = np.tile([sigma_px ** 2, 0.0, sigma_px ** 2], (P, 17, 1))
    return wire.Feedback2D(net.camera.name, capture_ns, capture_ns, 0,
                           wire.Persons2D(boxes, np.ones(P), np.arange(P), view.pixels, view.in_image * 0.9, cov))


def _frames(net, feedback):
    pipeline = SensorPipeline(net.camera.name, SimulatedDetectorStage(net), SimulatedPoseStage(net),
                              CropTracker(period_s=1.0), heatmap=HeatmapSettings(cov_scale=HEATMAP_COV_SCALE))
    out = []
    for frame in range(0, 60):
        capture_ns = int(frame * 1e9 / FPS)
        fb = _wide_feedback(net, frame, capture_ns) if feedback else None
        message, use = pipeline.process(sim_image(net, frame), capture_ns, fb)
        assert use.outcome == ("used" if feedback else "none") or len(message.persons.ids) == 0
        out.append(message.persons)
    return out


def test_feedback_keeps_the_detections_confidence_spread_and_covariance_scale():
    net = SimulatedPoseNet.from_rig("h36m", 1, seed=3, persons=1, seconds=5.0, fps=FPS)
    pairs = [(a, b) for a, b in zip(_frames(net, False), _frames(net, True)) if len(a.ids) == len(b.ids) == 1]
    assert len(pairs) > 40
    plain, fused = zip(*pairs)
    conf_plain = np.concatenate([p.conf for p in plain])
    conf_fused = np.concatenate([p.conf for p in fused])
    # Read from the fused map itself, nearly every joint would have confidence 1 (eq. 5's peak ~ 14x).
    seen = (conf_plain > 0) & (conf_fused > 0)
    assert np.mean(conf_fused[seen] >= 0.999) < 0.2
    # Mostly the detection's own value (the peak moves a little); apart where the feedback moved a misplaced
    # peak onto the joint's faint true blob, which then reads as a joint the feedback put in.
    assert np.median(np.abs(conf_fused[seen] - conf_plain[seen])) < 0.05
    assert np.corrcoef(conf_plain[seen], conf_fused[seen])[0, 1] > 0.5
    # The covariance is the detection's (about the fused peak), not the 25 px feedback blob's.
    sigma_plain = np.sqrt(np.concatenate([p.cov for p in plain])[..., [0, 2]].mean(-1))[seen]
    sigma_fused = np.sqrt(np.concatenate([p.cov for p in fused])[..., [0, 2]].mean(-1))[seen]
    assert np.median(sigma_fused) < 1.5 * np.median(sigma_plain) < 15.0
    # Joints the detector missed but the feedback supports are put in (the paper's JDR gain).
    assert np.sum(conf_fused > 0) > np.sum(conf_plain > 0)
