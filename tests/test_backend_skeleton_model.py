"""Skeleton model: gtsam bone-length factor graph over triangulated joints (paper Sec. III-C)."""
import json
import subprocess
import sys

import numpy as np
import pytest
from edgepose.backend import covariances
from edgepose.backend.skeleton_model import PassThrough, SkeletonModel, make_skeleton_model
from edgepose.proto.joints import BONES, JOINT_INDEX, NUM_JOINTS
from helpers_backend_skel import bone_lengths, skeleton

pytest.importorskip("gtsam", reason="the skeleton model needs gtsam: pip install 'edgepose[backend]'")

PRIOR_LENGTHS = np.array([b.length_m for b in BONES])
WRIST, ELBOW = JOINT_INDEX["left_wrist"], JOINT_INDEX["left_elbow"]


def _cov6(sigmas, persons):
    """Packed diagonal covariances (persons, J, 6) with per-axis sigmas."""
    cov = np.zeros((persons, NUM_JOINTS, 6))
    cov[..., 0], cov[..., 3], cov[..., 5] = np.square(sigmas)
    return cov


def test_outlier_joint_is_pulled_back_to_a_bone_consistent_position():
    truth = skeleton(0.4, 0.3)[None]
    joints = truth.copy()
    direction = (truth[0, WRIST] - truth[0, ELBOW]) / np.linalg.norm(truth[0, WRIST] - truth[0, ELBOW])
    joints[0, WRIST] += 0.20 * direction  # forearm 0.45 m instead of 0.25 m
    cov = _cov6([0.01, 0.01, 0.01], 1)
    cov[0, WRIST] = [0.1 ** 2, 0, 0, 0.1 ** 2, 0, 0.1 ** 2]  # the outlier is poorly triangulated
    out = SkeletonModel().fit(joints, cov, np.ones((1, NUM_JOINTS)))
    # Along the bone the fit weighs a 0.1 m unary against the 0.063 m bone prior: the wrist moves back
    # by 0.1^2 / (0.1^2 + 0.063^2) = 72 % of the excess, less what the elbow (1 cm) absorbs.
    error_before = np.linalg.norm(joints[0, WRIST] - truth[0, WRIST])
    error_after = np.linalg.norm(out.joints[0, WRIST] - truth[0, WRIST])
    assert error_after < 0.4 * error_before
    forearm = np.linalg.norm(out.joints[0, WRIST] - out.joints[0, ELBOW])
    assert abs(forearm - 0.25) < 0.4 * 0.20
    others = np.arange(NUM_JOINTS) != WRIST
    assert np.linalg.norm(out.joints[0, others] - truth[0, others], axis=-1).max() < 0.02


def test_bone_factors_reduce_mpjpe_on_noisy_skeletons():
    rs = np.random.RandomState(3)
    persons = 60
    truth = np.stack([skeleton(phase, 0.3) for phase in rs.uniform(0, 2 * np.pi, persons)])
    sigmas = np.array([0.02, 0.02, 0.05])  # depth-elongated, as triangulation from a camera ring gives
    joints = truth + rs.randn(*truth.shape) * sigmas
    out = SkeletonModel().fit(joints, _cov6(sigmas, persons), np.ones((persons, NUM_JOINTS)))
    before = np.linalg.norm(joints - truth, axis=-1).mean()
    after = np.linalg.norm(out.joints - truth, axis=-1).mean()
    assert after < 0.85 * before
    assert np.abs(bone_lengths(out.joints) - PRIOR_LENGTHS).mean() < 0.5 * np.abs(
        bone_lengths(joints) - PRIOR_LENGTHS).mean()


def test_marginals_are_positive_definite_and_no_larger_than_the_measurements():
    rs = np.random.RandomState(4)
    persons = 5
    truth = np.stack([skeleton(p, 0.3) for p in range(persons)])
    factors = rs.randn(persons, NUM_JOINTS, 3, 3) * 0.03
    full = factors @ np.swapaxes(factors, -1, -2) + 1e-4 * np.eye(3)
    joints = truth + rs.randn(*truth.shape) * 0.02
    out = SkeletonModel(min_sigma_m=1e-3).fit(joints, covariances.pack(full), np.ones((persons, NUM_JOINTS)))
    marginal = covariances.unpack(out.cov)
    assert np.linalg.eigvalsh(marginal).min() > 0
    # Bone factors only add information: the posterior is below the unary covariance (Loewner order).
    assert np.linalg.eigvalsh(full - marginal).min() > -1e-9


def test_missing_joints_are_absent_or_taken_from_the_prediction():
    truth = skeleton(0.0, 0.0)[None]
    conf = np.ones((1, NUM_JOINTS))
    conf[0, WRIST] = 0.0
    joints = truth.copy()
    joints[0, WRIST] = np.nan  # absent joints may carry any value
    cov = _cov6([0.01] * 3, 1)
    model = SkeletonModel()
    alone = model.fit(joints, cov, conf)
    assert alone.conf[0, WRIST] == 0 and not alone.joints[0, WRIST].any() and not alone.cov[0, WRIST].any()
    assert np.isfinite(alone.joints).all()

    predicted = truth + np.array([0.03, 0.0, 0.0])
    prior_conf = np.full((1, NUM_JOINTS), 0.8)
    with_prior = model.fit(joints, cov, conf, predicted, _cov6([0.12] * 3, 1), prior_conf)
    assert with_prior.conf[0, WRIST] == pytest.approx(0.8 * model.unmeasured_conf_scale)
    assert np.linalg.norm(with_prior.joints[0, WRIST] - predicted[0, WRIST]) < 0.05
    # The measured joints keep their own confidence; the weak prediction (0.12 m) barely moves them.
    assert np.array_equal(with_prior.conf[0, conf[0] > 0], conf[0, conf[0] > 0])
    assert np.abs(with_prior.joints[0, ~np.isnan(joints[0, :, 0])] - truth[0, conf[0] > 0]).max() < 0.01


def test_warm_start_from_the_prediction_reaches_the_same_optimum():
    rs = np.random.RandomState(5)
    truth = skeleton(1.0, 0.3)[None]
    joints = truth + rs.randn(*truth.shape) * 0.03
    cov, conf = _cov6([0.03] * 3, 1), np.ones((1, NUM_JOINTS))
    model = SkeletonModel(iterations=20, tolerance=1e-9, motion_prior=False)   # the start only, not a factor
    cold = model.fit(joints, cov, conf)
    warm = model.fit(joints, cov, conf, truth + 0.02, cov, conf)
    assert np.abs(cold.joints - warm.joints).max() < 1e-4


def test_empty_and_fully_absent_persons():
    model = SkeletonModel()
    empty = model.fit(np.zeros((0, NUM_JOINTS, 3)), np.zeros((0, NUM_JOINTS, 6)), np.zeros((0, NUM_JOINTS)))
    assert empty.joints.shape == (0, NUM_JOINTS, 3) and empty.cov.shape == (0, NUM_JOINTS, 6)
    ones = np.ones((1, NUM_JOINTS))
    ghost = model.fit(np.ones((1, NUM_JOINTS, 3)), np.full((1, NUM_JOINTS, 6), np.inf), ones)
    assert not ghost.conf.any() and not ghost.joints.any()


def test_bad_shapes_and_parameters_are_rejected_with_the_fix():
    model = SkeletonModel()
    with pytest.raises(ValueError, match=r"triangulated joints have shape \(2, 16, 3\)"):
        model.fit(np.zeros((2, 16, 3)), np.zeros((2, 16, 6)), np.zeros((2, 16)))
    with pytest.raises(ValueError, match="predictions for"):
        model.fit(np.zeros((2, 17, 3)), np.zeros((2, 17, 6)), np.zeros((2, 17)),
                  np.zeros((1, 17, 3)), np.zeros((1, 17, 6)), np.zeros((1, 17)))
    with pytest.raises(ValueError, match="iterations"):
        SkeletonModel(iterations=0)


def test_plain_mode_passes_the_triangulation_through():
    rs = np.random.RandomState(6)
    joints, cov, conf = rs.randn(3, NUM_JOINTS, 3), rs.rand(3, NUM_JOINTS, 6), rs.rand(3, NUM_JOINTS)
    out = make_skeleton_model(enabled=False).fit(joints, cov, conf)
    assert isinstance(make_skeleton_model(enabled=False), PassThrough)
    assert all(np.array_equal(a, b) for a, b in zip(out, (joints, cov, conf)))
    assert isinstance(make_skeleton_model(enabled=True, iterations=3, solver="gtsam"), SkeletonModel)


def test_bench_skeleton_command_prints_its_figures():
    result = subprocess.run([sys.executable, "-m", "edgepose.cli", "bench", "skeleton", "--persons", "2",
                             "--frames", "3", "--json"], capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    figures = json.loads(result.stdout)
    assert figures["persons"] == 2 and figures["ms_per_person"] > 0
    assert figures["mpjpe_fit_mm"] < figures["mpjpe_input_mm"]
    bad = subprocess.run([sys.executable, "-m", "edgepose.cli", "bench", "skeleton", "--persons", "0"],
                         capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2 and "--persons" in bad.stderr


def test_without_gtsam_the_error_names_the_fix_and_plain_mode_still_works():
    script = (
        "import sys; sys.modules['gtsam'] = None\n"
        "from edgepose.backend.skeleton_model import SkeletonModel, make_skeleton_model\n"
        "make_skeleton_model(enabled=False)\n"
        "try:\n    SkeletonModel()\nexcept ImportError as error:\n    print(error)\n"
    )
    result = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stderr
    assert "edgepose[backend]" in result.stdout and "--no-skeleton-model" in result.stdout


def test_marginals_match_the_linearised_posterior_of_one_bone():
    nose, eye = JOINT_INDEX["nose"], JOINT_INDEX["left_eye"]
    bone = next(b for b in BONES if (b.parent, b.child) == (nose, eye))
    joints = np.zeros((1, NUM_JOINTS, 3))
    joints[0, nose], joints[0, eye] = [0.0, 0.0, 1.6], [0.07, 0.02, 1.63]     # 0.079 m: longer than the prior
    conf = np.zeros((1, NUM_JOINTS))
    conf[0, [nose, eye]] = 1.0
    unary = np.array([[4e-4, 1e-4, 0.0], [1e-4, 3e-4, 0.0], [0.0, 0.0, 2e-4]])
    cov = np.tile(covariances.pack(unary), (1, NUM_JOINTS, 1))
    out = SkeletonModel(iterations=50, tolerance=1e-12).fit(joints, cov, conf)
    x = out.joints[0, [nose, eye]]
    u = (x[1] - x[0]) / np.linalg.norm(x[1] - x[0])
    jacobian = np.concatenate([-u, u])[None]
    information = np.kron(np.eye(2), np.linalg.inv(unary)) + jacobian.T @ jacobian / bone.sigma_m ** 2
    expected = np.linalg.inv(information)
    got = covariances.unpack(out.cov[0, [nose, eye]])
    assert np.allclose(got[0], expected[:3, :3], rtol=1e-6) and np.allclose(got[1], expected[3:, 3:], rtol=1e-6)
    assert out.conf[0].sum() == 2.0 and not out.cov[0, conf[0] == 0].any()
