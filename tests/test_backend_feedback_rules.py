"""The replay's feedback fusion follows the sensor's rules (backend.feedback_rules): exact detections are left
alone by the feedback, clearly seen joints are protected from distant feedback, unsure ones are pulled, and
the whole replay on exact detections stays on the truth with feedback on."""
import numpy as np
from edgepose.backend.detections import Recording, persons_from_keypoints
from edgepose.backend.feedback_rules import fuse_joints, heatmap_px, sensor_feedback_rules
from edgepose.backend.pipeline import pipeline_from_config
from edgepose.backend.replay import EPOCH_NS, fuse_feedback, replay
from edgepose.backend.synthetic import ring_rig, walking_persons
from edgepose.proto.config import parse_backend_config, parse_sensor_config
from edgepose.proto.wire import Persons2D

RULES = sensor_feedback_rules()


def _person(joints: np.ndarray, conf: float, cov: float) -> Persons2D:
    """One person with joints (17, 2) at one confidence and isotropic covariance (px^2)."""
    box = np.concatenate([joints.min(axis=0), joints.max(axis=0)])[None]
    return Persons2D(box, np.ones(1), np.zeros(1, dtype=np.int64), joints[None], np.full((1, 17), conf),
                     np.tile([cov, 0.0, cov], (1, 17, 1)))


def _body(rng) -> np.ndarray:
    """17 joints spread over a 200 px tall person (one heatmap px is 1.25 x 200 / 64 = 3.9 image px)."""
    return np.column_stack([rng.uniform(300, 360, 17), np.linspace(100, 300, 17)])


def test_rules_are_the_sensor_configs():
    config = parse_sensor_config("feedback: {protect_conf: 0.6, snap_px: 3}\nheatmap: {valid_threshold: 0.2}")
    rules = sensor_feedback_rules(config)
    assert (rules.protect_conf, rules.snap_px, rules.valid_threshold) == (0.6, 3, 0.2)
    assert RULES.protect_conf == parse_sensor_config("{}")["feedback"]["protect_conf"]
    box = np.array([[0.0, 0.0, 60.0, 200.0], [0.0, 0.0, 300.0, 200.0]])   # tall: by height; wide: by width / aspect
    np.testing.assert_allclose(heatmap_px(box, RULES), [1.25 * 200 / 64, 1.25 * 400 / 64])
    point = np.array([[5.0, 5.0, 5.0, 5.0]])                            # a person of one joint: the smallest crop
    np.testing.assert_allclose(heatmap_px(point, RULES), [RULES.crop_min_px / 64])


def test_a_person_of_one_joint_is_fused_finitely():
    cell = heatmap_px(np.array([[5.0, 5.0, 5.0, 5.0]]), RULES)        # no extent: the smallest crop's
    out = fuse_joints(np.zeros((1, 2)), np.array([[9.0, 0.0, 9.0]]), np.array([0.5]), np.ones((1, 2)),
                      np.array([[25.0, 0.0, 25.0]]), np.array([0.9]), cell, RULES)
    assert all(np.isfinite(a).all() for a in out) and out.conf[0] > 0.5


def test_an_exact_detection_is_left_alone_by_a_nearby_prediction():
    rng = np.random.RandomState(0)
    truth = _body(rng)
    for conf in (0.95, 0.6):   # above and below protect_conf: the snap keeps both
        det = _person(truth, conf, 9.0)
        fb = _person(truth + rng.normal(0, 2.0, truth.shape), 0.9, 25.0)   # a prediction a few px off
        out = fuse_feedback(det, fb)
        np.testing.assert_array_equal(out.joints, det.joints)
        np.testing.assert_array_equal(out.cov, det.cov)
        assert np.all(out.conf > det.conf) and np.all(out.conf <= 1.0)   # agreement raises the confidence


def test_a_clearly_seen_joint_is_not_moved_by_distant_feedback():
    rng = np.random.RandomState(1)
    truth = _body(rng)
    cell = heatmap_px(_person(truth, 0.9, 9.0).boxes, RULES)[0]
    moved = truth.copy()
    moved[5] += [6 * RULES.match_sigma_px * cell, 0.0]        # twice protect_sigmas x match_sigma away
    det, fb = _person(truth, 0.9, 9.0), _person(moved, 0.9, 9.0)
    out = fuse_feedback(det, fb)
    np.testing.assert_array_equal(out.joints[0, 5], truth[5])
    np.testing.assert_array_equal(out.cov[0, 5], det.cov[0, 5])
    assert out.conf[0, 5] == det.conf[0, 5]
    unsure = fuse_feedback(_person(truth, 0.5, 9.0), fb)       # the same joint the net is unsure of is corrected
    pull = unsure.joints[0, 5, 0] - truth[5, 0]
    assert pull > 0
    # The sensor's snap: placed at the detection's highest point within snap_px of the fused peak.
    fused_peak = truth[5, 0] + (moved[5, 0] - truth[5, 0]) * 9.0 / (9.0 + 9.0 + (RULES.sigma_floor_px * cell) ** 2)
    np.testing.assert_allclose(pull, fused_peak - truth[5, 0] - RULES.snap_px * cell)
    assert unsure.cov[0, 5, 0] > 9.0 + pull ** 2 - 1e-9        # the detection's spread about the moved joint


def test_a_joint_below_the_sensor_threshold_takes_the_fused_peak_and_the_feedbacks_covariance():
    det_cov, fb_cov = np.array([[16.0, 0.0, 16.0]]), np.array([[4.0, 1.0, 4.0]])
    cell = np.array([3.0])
    out = fuse_joints(np.zeros((1, 2)), det_cov, np.array([0.2]), np.array([[6.0, -3.0]]), fb_cov,
                      np.array([0.8]), cell, RULES)
    rendered = np.array([[4.0, 1.0], [1.0, 4.0]]) + (RULES.sigma_floor_px * 3.0) ** 2 * np.eye(2)
    product = np.linalg.inv(np.eye(2) / 16.0 + np.linalg.inv(rendered))
    np.testing.assert_allclose(out.joints[0], product @ np.linalg.inv(rendered) @ [6.0, -3.0])
    np.testing.assert_allclose(out.cov[0], [rendered[0, 0], rendered[0, 1], rendered[1, 1]])
    assert out.conf[0] == 0.2


def _exact_recording(cameras, truth) -> Recording:
    frames = []
    for joints in truth:
        views = {}
        for cam in cameras:
            kp = np.concatenate([np.stack([cam.project(p) for p in joints]), np.ones(joints.shape[:2] + (1,))], axis=-1)
            views[cam.name] = persons_from_keypoints(kp)
        frames.append(views)
    return Recording(frames, {cam.name: cam.name for cam in cameras})


def _replay_error_mm(cameras, truth, feedback: bool) -> float:
    pipeline = pipeline_from_config(cameras, parse_backend_config("{}"))
    errors = []
    for k, result in replay(_exact_recording(cameras, truth), pipeline, fps=30.0, feedback=feedback):
        if k >= 10:   # tracks published, bones learnt a little
            skeletons = result.skeletons
            for joints in skeletons.joints:
                errors.append(np.linalg.norm(truth[k][:, None] - joints[None], axis=-1).mean(axis=-1).min())
    assert errors
    return 1e3 * float(np.mean(errors))


def test_exact_detections_through_the_replay_stay_on_the_truth_with_feedback():
    cameras = ring_rig(4)
    truth = walking_persons(2, 40, fps=30.0)
    with_feedback = _replay_error_mm(cameras, truth, True)
    assert with_feedback < 1.0
    assert with_feedback <= _replay_error_mm(cameras, truth, False) + 0.05


def test_the_replay_reports_the_feedback_age_so_the_backend_predicts_one_frame_ahead():
    cameras = ring_rig(4)
    truth = walking_persons(1, 6, fps=30.0)
    pipeline = pipeline_from_config(cameras, parse_backend_config("{}"))
    period_ns = int(round(1e9 / 30.0))
    ahead = [{fb.target_ns - (EPOCH_NS + k * period_ns) for fb in result.feedback.values()}
             for k, result in replay(_exact_recording(cameras, truth), pipeline, fps=30.0)]
    assert ahead[0] == {0}                      # no age reported yet: the backend's own latency, 0 here
    assert all(a == {period_ns} for a in ahead[1:]), ahead   # then the capture of the frame that uses it
