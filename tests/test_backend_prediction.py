"""Prediction and feedback reprojection: constant-velocity extrapolation, delay estimate, UT into cameras."""
import numpy as np
import pytest
from edgepose.backend import covariances
from edgepose.backend.prediction import DelayEstimator, joint_velocities, predict, reproject
from edgepose.backend.tracking import Tracker
from edgepose.proto.camera import Camera, CameraRig
from edgepose.proto.joints import NUM_JOINTS
from edgepose.proto.wire import Feedback2D, decode_feedback2d, encode_feedback2d
from helpers_backend_skel import place, skeleton, walkers

# World z up; the camera at (0, -4, 1.2) looks along +y (image x = world x, image y = world -z).
R_LOOK_Y = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])


def _camera(dist=(-0.25, 0.08, 0.001, -0.001, 0.0), centre=(0.0, -4.0, 1.2), size=(1280, 720), name="cam1"):
    K = [[900.0, 0.0, 640.0], [0.0, 900.0, 360.0], [0.0, 0.0, 1.0]]
    return Camera(name, size, K, dist, R_LOOK_Y, -R_LOOK_Y.dot(centre))


def _constant_velocity_history(velocity, times_s, start=(0.0, 0.0)):
    """(1, H) times ns and (1, H, J, 3) joints of a rigid skeleton moving at `velocity` (m/s, 3D)."""
    base = place(skeleton(0.0, 0.0), start[0], start[1], 0.3)
    joints = base[None] + np.asarray(times_s)[:, None, None] * np.asarray(velocity)
    return (np.asarray(times_s) * 1e9).astype(np.int64)[None], joints[None]


def test_constant_velocity_motion_is_extrapolated_exactly():
    velocity = np.array([1.1, -0.4, 0.05])
    times = np.array([0.0, 0.031, 0.068, 0.1, 0.135])          # irregular frame spacing
    stamps, joints = _constant_velocity_history(velocity, times)
    conf = np.ones((1, len(times), NUM_JOINTS))
    conf[0, 2, 4] = 0.0                                         # a joint missed in one frame
    v = joint_velocities(stamps, joints, conf, frames=3)
    assert np.abs(v - velocity).max() < 1e-9
    cov = np.zeros((1, NUM_JOINTS, 6))
    ahead = predict(joints[:, -1], cov, conf[:, -1], v, 0.1, noise_m=0.12)
    _, truth = _constant_velocity_history(velocity, [0.235])
    assert np.abs(ahead.joints - truth[:, 0]).max() < 1e-9
    assert np.allclose(covariances.unpack(ahead.cov), 0.12 ** 2 * np.eye(3))


def test_velocity_uses_only_the_last_frames_and_seen_joints():
    stamps = np.array([[0, 10 ** 8, 2 * 10 ** 8, 3 * 10 ** 8]])
    joints = np.zeros((1, 4, NUM_JOINTS, 3))
    joints[0, :, :, 0] = np.array([5.0, 0.0, 0.1, 0.2])[:, None]   # a jump before the averaging window
    conf = np.ones((1, 4, NUM_JOINTS))
    conf[0, :, 0] = [1, 1, 0, 0]                                 # joint 0 not seen lately: no velocity
    v = joint_velocities(stamps, joints, conf, frames=2)
    assert np.allclose(v[0, 1:, 0], 1.0) and not v[0, 0].any()
    with pytest.raises(ValueError, match="velocity_frames"):
        joint_velocities(stamps, joints, conf, frames=0)


def test_tracker_predicts_a_walker_ahead_by_the_delay():
    velocity = np.array([0.9, 0.3, 0.0])
    times = np.arange(6) / 30.0
    _, joints = _constant_velocity_history(velocity, times)
    tracker = Tracker(min_hits=2)
    rs = np.random.RandomState(0)
    for t, frame in zip(times, joints[0]):
        noisy = frame[None] + rs.randn(1, NUM_JOINTS, 3) * 0.005
        tracker.update(int(t * 1e9) + 1, noisy, np.zeros((1, NUM_JOINTS, 6)), np.ones((1, NUM_JOINTS)))
    ids, ahead = tracker.predict(int((times[-1] + 0.1) * 1e9) + 1)
    _, truth = _constant_velocity_history(velocity, [times[-1] + 0.1])
    # Velocity from 3 intervals of 1/30 s with 5 mm noise: sigma ~ 5 mm * sqrt(2) / 0.1 s ~ 0.07 m/s,
    # times the 0.1 s horizon, plus the last position's 5 mm.
    assert len(ids) == 1
    assert np.linalg.norm(ahead.joints[0] - truth[0, 0], axis=-1).mean() < 0.03


def test_the_prediction_covariance_grows_to_the_target_time():
    """Feedback predicted for a target after the frame set is that much less certain: its covariance grows by
    (growth sigma x time since the joint's last measurement, up to the target)^2, not only to the frame set."""
    velocity = np.array([0.9, 0.3, 0.0])
    times = np.arange(6) / 30.0
    _, joints = _constant_velocity_history(velocity, times)
    tracker = Tracker(min_hits=2)
    cov = np.tile([1e-4, 0, 0, 1e-4, 0, 1e-4], (1, NUM_JOINTS, 1))
    for t, frame in zip(times, joints[0]):
        tracker.update(int(t * 1e9), frame[None], cov, np.ones((1, NUM_JOINTS)))
    now = int(times[-1] * 1e9)
    _, at_now = tracker.predict(now)
    for horizon_s in (0.05, 0.3):
        _, ahead = tracker.predict(now + int(horizon_s * 1e9))
        grown = ahead.cov[0, :, [0, 3, 5]] - at_now.cov[0, :, [0, 3, 5]]
        np.testing.assert_allclose(grown, np.tile((tracker.growth_sigma * horizon_s) ** 2, (3, 1)), rtol=1e-6)


def test_unscented_reprojection_agrees_with_monte_carlo():
    camera = _camera()
    rs = np.random.RandomState(1)
    joints = place(skeleton(0.0, 0.0), 0.8, 0.0, 0.0)[None]      # 4 m away, towards the image edge
    factors = rs.randn(1, NUM_JOINTS, 3, 3) * 0.06
    full = factors @ np.swapaxes(factors, -1, -2) + 0.02 ** 2 * np.eye(3)
    persons, = reproject(CameraRig([camera]), joints, covariances.pack(full), np.ones((1, NUM_JOINTS)), np.array([7]))
    assert persons.conf.all() and persons.ids.tolist() == [7]
    noise = np.einsum("jab,jnb->jna", np.linalg.cholesky(full[0]), rs.randn(NUM_JOINTS, 40000, 3))
    samples = joints[0][:, None] + noise
    pixels = camera.project(samples)                            # (J, N, 2)
    mc_mean = pixels.mean(axis=1)
    centred = pixels - mc_mean[:, None]
    mc_cov = np.einsum("jni,jnk->jik", centred, centred) / pixels.shape[1]
    ut_cov = covariances.unpack(persons.cov[0])
    # Monte Carlo error of the sample covariance is ~ sqrt(2 / N) = 0.7 %; the UT's own error is second
    # order in sigma / depth (~ 1 %). The projected mean alone is 0.8 px off the Monte Carlo mean.
    assert np.abs(persons.joints[0] - mc_mean).max() < 0.5
    relative = np.linalg.norm(ut_cov - mc_cov, axis=(1, 2)) / np.linalg.norm(mc_cov, axis=(1, 2))
    assert relative.max() < 0.03


def test_joints_outside_the_image_or_behind_the_camera_are_absent():
    camera = _camera()
    cov = np.tile([1e-4, 0, 0, 1e-4, 0, 1e-4], (3, NUM_JOINTS, 1))
    inside = place(skeleton(0.0, 0.0), 0.0, 0.0, 0.0)
    half_out = place(skeleton(0.0, 0.0), 3.3, 0.0, np.pi / 2)    # straddles the right image edge
    behind = place(skeleton(0.0, 0.0), 0.0, -6.0, 0.0)           # 2 m behind the camera
    conf = np.full((3, NUM_JOINTS), 0.9)
    conf[0, 3] = 0.0                                             # absent in the prediction itself
    far = _camera(centre=(0.0, -10.0, 1.2), name="far")                     # 4 m behind the first, same direction
    persons, from_far = reproject(CameraRig([camera, far]), np.stack([inside, half_out, behind]), cov, conf,
                                  np.array([1, 2, 3]))
    assert persons.ids.tolist() == [1, 2]                        # nothing of person 3 is visible
    assert 3 in from_far.ids.tolist()                            # but the far camera sees it
    assert persons.conf[0, 3] == 0 and persons.conf[0, np.arange(NUM_JOINTS) != 3].all()
    projected = camera.project(half_out)
    outside = ~camera.in_image(projected)
    assert outside.any() and (~outside).any()
    assert np.array_equal(persons.conf[1] > 0, ~outside)
    absent = persons.conf == 0
    assert not persons.joints[absent].any() and not persons.cov[absent].any()
    visible = persons.joints[1][~outside]
    assert np.allclose(persons.boxes[1], [*visible.min(axis=0), *visible.max(axis=0)])
    assert persons.scores[1] == pytest.approx(0.9)
    # The feedback is a valid wire message.
    message = Feedback2D("cam1", 10 ** 18, 10 ** 18, 10 ** 8, persons)
    decoded = decode_feedback2d(encode_feedback2d(message))
    assert np.allclose(decoded.persons.joints, persons.joints, atol=0.1)


def test_points_folded_back_by_the_distortion_are_absent():
    camera = _camera(dist=(-0.4, 0.0, 0.0, 0.0, 0.0))
    # At 56 degrees off axis (normalised radius 1.5) k1 = -0.4 maps the point to radius 0.15, inside the image.
    point = np.array([[1.5 * 4.0, 0.0, 1.2]])
    assert camera.in_image(camera.project(point)).all()
    joints = np.zeros((1, NUM_JOINTS, 3))
    joints[0, :] = place(skeleton(0.0, 0.0), 0.0, 0.0, 0.0)
    joints[0, 0] = point
    persons, = reproject(CameraRig([camera]), joints, np.tile([1e-4, 0, 0, 1e-4, 0, 1e-4], (1, NUM_JOINTS, 1)),
                         np.ones((1, NUM_JOINTS)), np.array([0]))
    assert persons.conf[0, 0] == 0 and persons.conf[0, 1:].all()


def test_no_persons_give_an_empty_feedback():
    views = reproject(CameraRig([_camera(), _camera(centre=(1.0, -4.0, 1.2), name="cam2")]), np.zeros((0, NUM_JOINTS, 3)),
                      np.zeros((0, NUM_JOINTS, 6)), np.zeros((0, NUM_JOINTS)), np.zeros(0))
    assert len(views) == 2
    assert all(v.joints.shape == (0, NUM_JOINTS, 2) and v.boxes.shape == (0, 4) for v in views)


def _feedback_loop(estimator, frames, period_ns, backend_ns, transport_ns, clock_from=0):
    """Simulate one sensor and the backend: a frame captured at c is processed at c + backend_ns, its
    feedback reaches the sensor at c + transport_ns; the sensor keeps only the newest feedback, uses it if
    its target is not in the future (edgepose.device.feedback) and reports the age with its next frame.
    The backend's clock latency is observed from frame `clock_from` on. Returns the planned delays."""
    sent, delays = [], []                                       # (arrival, target) at the sensor
    for k in range(frames):
        capture = 10 ** 18 + k * period_ns
        arrived = [target for arrival, target in sent if arrival <= capture]
        age = capture - arrived[-1] if arrived and capture >= arrived[-1] else None
        now = capture + backend_ns
        estimator.observe_feedback_age("cam1", capture, age, now)
        if k >= clock_from:
            estimator.observe_latency(capture, now)
        target, delay = estimator.plan("cam1", capture, now)
        sent.append((capture + transport_ns, target))
        delays.append(delay)
    return delays


def test_delay_estimate_converges_to_the_loop_horizon():
    period = 33_333_333
    # Feedback arrives 70 ms after capture, so the newest usable one is 3 frames old: the horizon is 100 ms.
    delays = _feedback_loop(DelayEstimator(default_s=0.1), 60, period, 40 * 10 ** 6, 70 * 10 ** 6)
    assert delays[:3] == [40 * 10 ** 6] * 3                     # no age reported yet: the backend's latency
    assert all(abs(d - 3 * period) <= 1 for d in delays[-30:])  # then the ages: the loop's horizon


def test_delay_estimate_recovers_from_a_default_too_far_ahead():
    period = 33_333_333
    # 0.5 s ahead: the sensor never uses that feedback and reports no age; the clock brings the estimate down.
    estimator = DelayEstimator(default_s=0.5, max_sample_age_s=1.0)
    delays = _feedback_loop(estimator, 90, period, 40 * 10 ** 6, 70 * 10 ** 6, clock_from=30)
    assert all(d == 5 * 10 ** 8 for d in delays[:30])
    assert all(abs(d - 3 * period) <= 1 for d in delays[-30:])
    assert estimator.plan("cam2", 10 ** 18, 10 ** 18 + 90 * period)[1] == 40 * 10 ** 6   # other sensors: clock
    with pytest.raises(ValueError, match="default_s"):
        DelayEstimator(default_s=-1.0)


def test_pipeline_order_of_the_tracking_docstring_gives_feedback_on_the_truth():
    pytest.importorskip("gtsam", reason="the skeleton model needs gtsam: pip install 'edgepose[backend]'")
    from edgepose.backend.skeleton_model import SkeletonModel
    from edgepose.backend.synthetic import ring_rig

    times = np.arange(15) / 30.0
    starts, velocities = [(-1.0, 0.0), (1.0, 0.5)], [(0.8, 0.0), (-0.5, -0.5)]
    truth = walkers(times, starts, velocities)
    rs = np.random.RandomState(7)
    tracker, model = Tracker(), SkeletonModel()
    cov = np.tile([0.02 ** 2, 0, 0, 0.02 ** 2, 0, 0.02 ** 2], (2, NUM_JOINTS, 1))
    conf = np.full((2, NUM_JOINTS), 0.9)
    for t, frame in zip(times, truth):
        stamp = int(t * 1e9) + 1
        joints = frame + rs.randn(*frame.shape) * 0.02
        matches = tracker.match(stamp, joints, conf)
        prior = tracker.predict_for(matches, stamp)
        fitted = model.fit(joints, cov, conf, *prior)
        ids = tracker.update(stamp, *fitted, matches=matches)
    assert sorted(ids.tolist()) == [0, 1]
    # cam2 used earlier feedback (planned 100 ms ahead) 30 ms after its target: its horizon is 130 ms; the
    # other cameras have reported nothing and get the 100 ms default.
    rig, delays = CameraRig(ring_rig(4)), DelayEstimator(default_s=0.1)
    t, now = stamp, stamp + 30 * 10 ** 6
    earlier_target, _ = delays.plan("cam2", t - 2 * 10 ** 8, now - 2 * 10 ** 8)
    delays.observe_feedback_age("cam2", earlier_target + 30 * 10 ** 6, 30 * 10 ** 6, now)
    predicted = [tracker.predict(delays.plan(name, t, now)[0]) for name in rig.names]   # the docstring's code
    ahead = [np.stack(field) for field in zip(*(p for _, p in predicted))]
    views = reproject(rig, *ahead, predicted[0][0])
    horizons = [delays.plan(name, t, now)[1] * 1e-9 for name in rig.names]
    assert horizons == pytest.approx([0.1, 0.13, 0.1, 0.1])
    for camera, persons, horizon in zip(rig, views, horizons):
        assert len(persons.ids) == 2
        target = walkers(np.array([times[-1] + horizon]), starts, velocities)[0]
        for k, person in enumerate(persons.ids):
            true_px = camera.project(target[list(ids).index(person)])
            seen = persons.conf[k] > 0
            # 2 cm noise and the limb swing the linear model misses, 5 m away at f = 400 px: about 4 px.
            assert np.median(np.linalg.norm(persons.joints[k][seen] - true_px[seen], axis=-1)) < 8.0
        encode_feedback2d(Feedback2D(camera.name, t + int(horizon * 1e9), now, int(horizon * 1e9), persons))


def test_each_camera_can_have_its_own_horizon():
    rig = CameraRig([_camera(), _camera(centre=(1.0, -5.0, 1.4), name="cam2")])
    base = place(skeleton(0.0, 0.0), 0.0, 0.0, 0.0)
    per_camera = np.stack([base[None], base[None] + [0.3, 0.0, 0.0]])          # (C, P, J, 3)
    cov = np.tile([4e-4, 0, 0, 4e-4, 0, 4e-4], (2, 1, NUM_JOINTS, 1))
    conf = np.ones((2, 1, NUM_JOINTS))
    views = reproject(rig, per_camera, cov, conf, np.array([4]))
    for k, camera in enumerate(rig):
        alone, = reproject(CameraRig([camera]), per_camera[k], cov[k], conf[k], np.array([4]))
        assert np.allclose(views[k].joints, alone.joints) and np.allclose(views[k].cov, alone.cov)
    assert np.abs(views[0].joints - views[1].joints).max() > 10.0
    with pytest.raises(ValueError, match="2 cameras"):
        reproject(CameraRig([_camera()]), per_camera, cov, conf, np.array([4]))
