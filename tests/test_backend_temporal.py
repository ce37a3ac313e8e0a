"""The temporal model: the tracked constant-velocity prior in the skeleton fit (its product with a measured joint
and its covariance intersection, honest under slowly drifting detection errors), joints unmeasured for
tracking.max_unseen_s going absent, and prediction velocities from measured frames only."""
import numpy as np
import pytest
from edgepose.backend.jsonl import skeletons_to_json
from edgepose.backend.pipeline import Pipeline
from edgepose.backend.sync import FrameSet
from edgepose.backend.synthetic import frame_set, ring_rig, walking_persons
from edgepose.backend.tracking import Tracker
from edgepose.proto.joints import JOINT_INDEX, NUM_JOINTS
from edgepose.proto.wire import decode_skeletons3d
from helpers_backend_skel import walkers

pytest.importorskip("gtsam", reason="the skeleton model needs gtsam: pip install 'edgepose[backend]'")

PERIOD_NS = 33_333_333
T0 = 10 ** 18
WRIST = JOINT_INDEX["left_wrist"]


def _run(truth, noise_px, seed, hidden=None, **options):
    """The pipeline over synthetic detections of truth (T, P, J, 3) in a 4-camera ring; `hidden` (T, J) marks
    joints removed from every view. Returns the step results."""
    rig, rng = ring_rig(4), np.random.RandomState(seed)
    pipeline = Pipeline(rig, **options)
    results = []
    for k, frame in enumerate(truth):
        t = T0 + k * PERIOD_NS
        frames = frame_set(rig, frame, t, k, noise_px=noise_px, rng=rng)
        if hidden is not None and hidden[k].any():
            for sid, f in frames.items():
                conf = f.persons.conf.copy()
                conf[:, hidden[k]] = 0.0
                frames[sid] = f._replace(persons=f.persons._replace(conf=conf))
        results.append(pipeline.step(FrameSet(t, frames), now_ns=t))
    return results


def _mpjpe(truth, results, skip=10):
    """Mean over frames (after `skip`) and true persons of the error of the nearest published person."""
    errors = []
    for frame, result in list(zip(truth, results))[skip:]:
        out = result.skeletons
        present = out.conf > 0
        distance = np.linalg.norm(frame[:, None] - out.joints[None], axis=-1)
        errors.append(((distance * present).sum(-1) / np.maximum(present.sum(-1), 1)).min(axis=1).mean())
    return float(np.mean(errors))


@pytest.mark.parametrize("sequence", ["translating", "swinging limbs"])
def test_the_motion_prior_lowers_mpjpe_on_noisy_walking(sequence):
    times = np.arange(120) / 30.0
    truth = (walking_persons(2, 120, seed=1) if sequence == "translating" else
             walkers(times, [(-1.0, 0.0), (1.0, 0.5)], [(0.8, 0.0), (-0.5, -0.5)]))
    plain = _mpjpe(truth, _run(truth, 3.0, seed=2, motion_prior=False, feedback=False))
    # Independent (white) detection errors: the product of the Gaussians is the optimal fusion; the default
    # intersection, which allows for errors that persist over frames, keeps part of the gain.
    product = _mpjpe(truth, _run(truth, 3.0, seed=2, feedback=False, motion_fusion="product"))
    intersection = _mpjpe(truth, _run(truth, 3.0, seed=2, feedback=False))
    assert product < 0.85 * plain and product < intersection < 0.95 * plain, (product, intersection, plain)


def test_a_long_occlusion_goes_absent_after_max_unseen_without_drift():
    # One person walking at 1 m/s; the left wrist unseen by every camera for 110 frames (3.7 s).
    truth = walking_persons(1, 170, seed=3)
    hidden = np.zeros((170, NUM_JOINTS), dtype=bool)
    hidden[40:150, WRIST] = True
    results = _run(truth, 1.0, seed=4, hidden=hidden, max_unseen_s=0.5)
    unseen_ns = (np.arange(170) - 39) * PERIOD_NS          # since the last measurement, frame 39
    assert all(len(r.skeletons.ids) == 1 for r in results[5:])
    published = np.array([len(r.skeletons.ids) == 1 and r.skeletons.conf[0, WRIST] > 0 for r in results])
    assert published[20:40].all() and published[150:].all()
    occluded = np.arange(40, 150)
    assert published[occluded].tolist() == (unseen_ns[occluded] < 5 * 10 ** 8).tolist()
    # While it is predicted, the wrist follows the motion (the bug: an orbit of 0.46 m at a fixed bone length)
    # and its published covariance covers the error.
    for k in occluded[published[occluded]]:
        error = np.linalg.norm(results[k].skeletons.joints[0, WRIST] - truth[k, 0, WRIST])
        sigma = np.sqrt(results[k].skeletons.cov[0, WRIST, [0, 3, 5]].sum())
        assert error < min(0.08, 3 * sigma), (k, error, sigma)
    # Absent joints: null in JSON lines, conf 0 and zeros on the wire; the feedback has no wrist either.
    late = results[100]
    assert skeletons_to_json(late.skeletons, 100, 0.0)["persons"][0]["joints"][WRIST] is None
    wire = decode_skeletons3d(late.skeletons_payload)
    assert wire.conf[0, WRIST] == 0 and not wire.joints[0, WRIST].any()
    assert all(fb.persons.conf[:, WRIST].max(initial=0.0) == 0 for fb in late.feedback.values())
    assert any(fb.persons.conf[:, WRIST].max(initial=0.0) > 0 for fb in results[30].feedback.values())


def test_prediction_velocities_come_from_measured_frames_only():
    tracker = Tracker(min_hits=1, max_unseen_s=0.5)
    velocity = np.array([1.0, 0.5, 0.0])
    start = walkers(np.zeros(1), [(0.0, 0.0)], [(0.0, 0.0)])[0]
    cov = np.tile([1e-4, 0, 0, 1e-4, 0, 1e-4], (1, NUM_JOINTS, 1))
    conf = np.full((1, NUM_JOINTS), 0.9)
    measured = np.ones((1, NUM_JOINTS), dtype=bool)
    for k in range(10):
        joints = start + velocity * k / 30.0
        if k >= 5:   # the wrist is no longer measured; what the fit reports for it is some other place
            measured[0, WRIST] = False
            joints[0, WRIST] += [0.0, 0.0, 0.1 * (k - 4)]
        tracker.update(T0 + k * PERIOD_NS, joints, cov, conf, measured=measured)
    target = T0 + 12 * PERIOD_NS
    _, ahead = tracker.predict(target)
    expected = start[0, WRIST] + velocity * 12 / 30.0       # from the last measurement (k = 4) on, at v
    assert np.allclose(ahead.joints[0, WRIST], expected)
    # Confidence fades with the time unmeasured (5 frames = 0.167 s of 0.5 s), the covariance grows.
    assert ahead.conf[0, WRIST] == pytest.approx(0.9 * (1 - 5 / 30.0 / 0.5))
    assert ahead.cov[0, WRIST, 0] > ahead.cov[0, 0, 0]
    assert np.allclose(ahead.joints[0, 0], start[0, 0] + velocity * 12 / 30.0)
    # Unmeasured for max_unseen_s: no longer predicted, but the track still matches on its other joints.
    for k in range(10, 26):
        joints = start + velocity * k / 30.0
        tracker.update(T0 + k * PERIOD_NS, joints, cov, conf, measured=measured)
    _, ahead = tracker.predict(T0 + 26 * PERIOD_NS)
    assert ahead.conf[0, WRIST] == 0 and ahead.conf[0, 0] > 0 and len(tracker.tracks) == 1


@pytest.mark.parametrize("fusion", ["product", "intersection"])
@pytest.mark.parametrize("solver", ["numpy", "gtsam"])
def test_the_motion_prior_joins_a_measurement_as_one_gaussian(solver, fusion):
    from edgepose.backend import covariances
    from edgepose.backend.skeleton_model import make_skeleton_model

    rs = np.random.RandomState(6)
    truth = walkers(np.zeros(1), [(0.5, -0.2)], [(0.0, 0.0)])[0]
    factors = rs.randn(2, 1, NUM_JOINTS, 3, 3) * 0.02
    measured_cov, prior_cov = factors @ np.swapaxes(factors, -1, -2) + 1e-4 * np.eye(3)
    joints = truth + rs.randn(*truth.shape) * 0.02
    prior = truth + rs.randn(*truth.shape) * 0.02
    conf = np.full((1, NUM_JOINTS), 0.8)
    info_m, info_p = np.linalg.inv(measured_cov), np.linalg.inv(prior_cov)
    if fusion == "intersection":   # fast covariance intersection: each information weighted by the other's trace
        trace_m, trace_p = np.trace(measured_cov, axis1=-2, axis2=-1), np.trace(prior_cov, axis1=-2, axis2=-1)
        share = (trace_p / (trace_m + trace_p))[..., None, None]
        info_m, info_p = share * info_m, (1.0 - share) * info_p
    fused_cov = np.linalg.inv(info_m + info_p)
    fused_mean = np.einsum("...ab,...b->...a", fused_cov, np.einsum("...ab,...b->...a", info_m, joints)
                           + np.einsum("...ab,...b->...a", info_p, prior))
    kwargs = dict(iterations=30, solver=solver)
    fused = make_skeleton_model(motion_fusion=fusion, **kwargs).fit(
        joints, covariances.pack(measured_cov), conf, prior, covariances.pack(prior_cov), conf)
    off = make_skeleton_model(motion_prior=False, **kwargs)     # the prediction then is only the start
    by_hand = off.fit(fused_mean, covariances.pack(fused_cov), conf, prior, covariances.pack(prior_cov), conf)
    assert np.abs(fused.joints - by_hand.joints).max() < 1e-6
    assert np.abs(fused.cov - by_hand.cov).max() < 1e-6 * np.abs(by_hand.cov).max()
    ignored = off.fit(joints, covariances.pack(measured_cov), conf, prior, covariances.pack(prior_cov), conf)
    assert np.abs(ignored.joints - fused.joints).max() > 1e-3


def _drifting_nees(fusion: str) -> float:
    """NEES of the published covariances on a 4-camera ring whose detection errors drift slowly (per view and
    joint an AR(1) offset of 3 px, correlated over 0.8 s, as real detectors' are), each detection carrying
    its honest one-frame covariance."""
    from edgepose.backend.metrics import nees

    truth = walking_persons(1, 150, seed=5)
    rig, rng = ring_rig(4), np.random.RandomState(7)
    pipeline = Pipeline(rig, motion_fusion=fusion, feedback=False)
    keep = np.exp(-1.0 / 30.0 / 0.8)
    sigma_px = 3.0
    offset = rng.normal(0.0, sigma_px, (len(rig), 1, NUM_JOINTS, 2))
    errors, covs = [], []
    for k, frame in enumerate(truth):
        t = T0 + k * PERIOD_NS
        offset = keep * offset + np.sqrt(1 - keep ** 2) * rng.normal(0.0, sigma_px, offset.shape)
        frames = frame_set(rig, frame, t, k, noise_px=0.0, rng=rng)
        for c, (sid, f) in enumerate(frames.items()):
            persons = f.persons._replace(joints=f.persons.joints + offset[c, :len(f.persons.ids)],
                                         cov=np.where(f.persons.conf[..., None] > 0, [sigma_px ** 2, 0, sigma_px ** 2], 0))
            frames[sid] = f._replace(persons=persons)
        out = pipeline.step(FrameSet(t, frames), now_ns=t).skeletons
        if k >= 30 and len(out.ids):
            nearest = np.linalg.norm(frame[:, None] - out.joints[None], axis=-1).mean(axis=-1).argmin(axis=1)
            errors.append(out.joints[nearest] - frame)
            covs.append(out.cov[nearest])
    full = np.concatenate(covs)[..., [0, 1, 2, 1, 3, 4, 2, 4, 5]].reshape(-1, NUM_JOINTS, 3, 3)
    return nees(np.concatenate(errors), full)


def test_covariance_intersection_keeps_the_covariances_honest_under_drifting_errors():
    product, intersection = _drifting_nees("product"), _drifting_nees("intersection")
    assert 0.5 <= intersection <= 2.0 and intersection < 0.8 * product, (intersection, product)
