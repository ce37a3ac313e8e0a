"""Each track learns its person's bone lengths (backend.bone_lengths): against the simulator's true lengths,
and through the whole backend on exact detections (the population priors were its only error there)."""
import numpy as np
import pytest
from edgepose.backend import bone_lengths
from edgepose.backend.bone_lengths import BoneLearning, BoneStats
from edgepose.backend.detections import Recording, persons_from_keypoints
from edgepose.backend.metrics import match_persons
from edgepose.backend.pipeline import pipeline_from_config
from edgepose.backend.replay import replay
from edgepose.backend.tracking import Tracker
from edgepose.proto.config import parse_backend_config
from edgepose.proto.joints import BONES, JOINT_INDEX, NUM_JOINTS, VIRTUAL_POINTS
from edgepose.sim.detection_model import DetectionErrors, simulate_detections
from edgepose.sim.rigs import make_rig
from edgepose.sim.scene import simulate

PRIOR = np.array([b.length_m for b in BONES])
PERIOD_NS = 33_333_333


def _learn(scene, sigma_m, seed, learning=BoneLearning(), seen=None):
    """A tracker fed the scene's joints with white Gaussian noise of sigma_m per axis (and that covariance) as
    triangulations, only the joints `seen` (J,) bool (default all); returns its bone priors for the scene's
    persons after every frame."""
    rng = np.random.RandomState(seed)
    tracker = Tracker(bone_learning=learning)
    cov = np.zeros(scene.joints.shape[1:3] + (6,))
    cov[..., [0, 3, 5]] = sigma_m ** 2
    learned = []
    for k, truth in enumerate(scene.joints):
        t = 10 ** 18 + k * PERIOD_NS
        joints = truth + sigma_m * rng.standard_normal(truth.shape)
        conf = np.ones(truth.shape[:2]) if seen is None else np.tile(seen, (len(truth), 1)).astype(float)
        matches = tracker.match(t, joints, conf)
        learned.append(tracker.bones_for(matches))
        tracker.update(t, joints, cov, conf, matches=matches, triangulated=(joints, cov))
    return learned


def test_learned_lengths_approach_each_persons_true_lengths():
    scene = simulate((-3, -3, 3, 3), persons=3, seconds=6, fps=30, seed=4)
    learned = _learn(scene, sigma_m=0.02, seed=1)
    first, last = learned[1], learned[-1]
    population_error = np.abs(PRIOR - scene.bone_lengths).mean()
    assert np.abs(last.length_m - scene.bone_lengths).mean() < 0.2 * population_error
    assert np.abs(last.length_m - scene.bone_lengths).max() < 0.02
    # the sigma shrinks from the population's towards the natural spread, never below it
    assert (last.sigma_m < first.sigma_m).all() and (last.sigma_m >= BoneLearning().natural_sigma_m).all()


def test_noisy_samples_are_not_biased_long():
    """|d|^2 over-estimates a squared length by the trace of its covariance: without the correction 3 cm of
    noise per axis would make a 5 cm face bone about 8 cm long. From the neck to a shoulder (the hip centre to
    a hip) the shoulder's errors cancel in part: the two ends' covariances summed made those 1 cm short."""
    scene = simulate((-3, -3, 3, 3), persons=2, seconds=10, fps=30, seed=5)
    last = _learn(scene, sigma_m=0.03, seed=2, learning=BoneLearning(sample_s=0.05))[-1]
    error = last.length_m - scene.bone_lengths
    assert abs(error.mean()) < 0.004
    assert np.abs(error).max() < 0.02
    own_joint = [i for i, b in enumerate(BONES) if b.child in VIRTUAL_POINTS.get(b.parent, ())]
    assert len(own_joint) == 4 and abs(error[:, own_joint].mean()) < 0.002


def _body_error_m(learned, scene):
    """Mean absolute error of the learned limb and torso lengths (the bones the size factor links)."""
    body = bone_lengths.SIZE_LOADED > 0
    return np.abs(learned.length_m - scene.bone_lengths)[:, body].mean()


def test_a_shared_body_size_makes_short_tracks_learn_faster_than_each_bone_alone():
    """The simulator draws each person's bones with one size factor (sim.scene.draw_bone_lengths): in the
    first second of a track, every bone learning from all others is closer to the truth than each alone."""
    scene = simulate((-6, -6, 6, 6), persons=12, seconds=1, fps=30, seed=7)
    shared = _learn(scene, sigma_m=0.03, seed=1)
    alone = _learn(scene, sigma_m=0.03, seed=1, learning=BoneLearning(size_loading=0.0))
    for k in (1, 15, 29):
        assert _body_error_m(shared[k], scene) < 0.95 * _body_error_m(alone[k], scene), k


def test_bones_never_seen_follow_the_persons_size_from_the_others():
    """Only the legs and hips measured: the arms, shoulders and torso get each person's size from the legs
    (closer to the truth than the population's lengths, their sigma narrower), and stay at the population's
    prior with each bone alone."""
    scene = simulate((-6, -6, 6, 6), persons=40, seconds=1, fps=30, seed=8)
    seen = np.zeros(NUM_JOINTS, dtype=bool)
    seen[[JOINT_INDEX[n] for n in ("left_hip", "right_hip", "left_knee", "right_knee", "left_ankle",
                                   "right_ankle")]] = True
    def measured(point):
        return seen[list(VIRTUAL_POINTS.get(point, (point,)))].all()
    arms = np.array([not (measured(b.parent) and measured(b.child)) for b in BONES]) & (bone_lengths.SIZE_LOADED > 0)
    shared = _learn(scene, sigma_m=0.01, seed=2, seen=seen)[-1]
    alone = _learn(scene, sigma_m=0.01, seed=2, seen=seen, learning=BoneLearning(size_loading=0.0))[-1]
    truth = scene.bone_lengths[:, arms]
    assert np.abs(shared.length_m[:, arms] - truth).mean() < 0.9 * np.abs(PRIOR[arms] - truth).mean()
    np.testing.assert_allclose(alone.length_m[:, arms], np.broadcast_to(PRIOR[arms], truth.shape))
    assert (shared.sigma_m[:, arms] < alone.sigma_m[:, arms]).all()


def test_left_and_right_bones_share_one_estimate_and_unmatched_persons_get_the_population_prior():
    stats = BoneStats.empty(1)
    scene = simulate((-3, -3, 3, 3), persons=1, seconds=0.2, fps=30, seed=6)
    cov = np.tile(1e-4 * np.array([1.0, 0, 0, 1, 0, 1]), (1, NUM_JOINTS, 1))
    bone_lengths.observe(stats, np.array([0]), scene.joints[0], cov, np.ones((1, NUM_JOINTS), dtype=bool),
                         np.ones(1))
    learned = bone_lengths.estimate(stats, np.array([0]), BoneLearning())
    mirrored = bone_lengths.POOLED
    assert len(set(mirrored.tolist())) == 10       # 8 left/right pairs and two middle bones
    assert np.array_equal(learned.length_m[0], learned.length_m[0, mirrored])
    tracker = Tracker()
    none = tracker.bones_for(np.array([-1, -1]))
    assert np.allclose(none.length_m, PRIOR) and none.length_m.shape == (2, len(BONES))
    assert Tracker(bone_learning=BoneLearning(enabled=False)).bones_for(np.array([-1])) is None
    with pytest.raises(ValueError, match="natural_sigma_m"):
        BoneLearning(natural_sigma_m=0.0).checked()


def _clean_mpjpe(config_yaml):
    """The backend (replay, feedback on) over exact detections of 2 persons in the 5-camera shelf rig, 3 s:
    MPJPE in metres over the frames after the tracks are published."""
    rig = make_rig("shelf")
    scene = simulate(rig.area, persons=2, seconds=3, fps=30, seed=3)
    detections = simulate_detections(rig.cameras, scene, DetectionErrors.clean(), seed=3)
    frames = [{cam.name: persons_from_keypoints(d.frame(t)) for cam, d in zip(rig.cameras, detections)}
              for t in range(len(scene.joints))]
    pipeline = pipeline_from_config(list(rig.cameras), parse_backend_config(config_yaml), default_delay_s=1 / 30)
    errors = []
    for k, result in replay(Recording(frames, {}), pipeline, fps=30):
        out = result.skeletons
        poses = np.where(out.conf[..., None] > 0, out.joints, np.nan)
        for g, m in match_persons(poses, scene.joints[k], max_distance=0.5):
            errors.append(np.linalg.norm(poses[m] - scene.joints[k, g], axis=-1))
    errors = np.concatenate(errors[6:])
    return float(np.nanmean(errors))


def test_exact_detections_give_sub_millimetre_3d_and_the_population_priors_pull_them_off():
    pytest.importorskip("numba", reason="the backend kernels: pip install 'edgepose[backend]'")
    learned = _clean_mpjpe("{}")
    population = _clean_mpjpe("skeleton_model: {learn_bones: false}")
    assert learned < 0.001 and population > 10 * learned, (learned, population)
