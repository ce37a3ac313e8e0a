"""The batched numpy skeleton model against gtsam's (the reference) on random persons, and its edge cases."""
import numpy as np
import pytest
from edgepose.backend import covariances
from edgepose.backend.skeleton_batched import BatchedSkeletonModel
from edgepose.backend.skeleton_model import BoneLengths, SkeletonModel, make_skeleton_model
from edgepose.proto.config import parse_backend_config
from edgepose.proto.joints import BONES, JOINT_INDEX, NUM_JOINTS
from helpers_backend_skel import skeleton

gtsam = pytest.importorskip("gtsam", reason="the reference solver needs gtsam: pip install 'edgepose[backend]'")


def _random_persons(rs, persons, noise_m=0.02, missing=0.15):
    """Walking persons somewhere in a room with noisy joints, random full covariances of a few cm, some
    joints missing, and a prediction (some joints only there) as the pipeline passes it."""
    truth = np.stack([skeleton(phase, 0.3) for phase in rs.uniform(0, 2 * np.pi, persons)])
    truth += rs.uniform(-3, 3, (persons, 1, 3)) * [1, 1, 0]
    factors = rs.randn(persons, NUM_JOINTS, 3, 3) * noise_m / np.sqrt(3)
    full = factors @ np.swapaxes(factors, -1, -2) + (0.4 * noise_m) ** 2 * np.eye(3)
    joints = truth + np.einsum("pjab,pjb->pja", np.linalg.cholesky(full), rs.randn(persons, NUM_JOINTS, 3))
    conf = np.where(rs.uniform(size=(persons, NUM_JOINTS)) < missing, 0.0, rs.uniform(0.4, 1.0, (persons, NUM_JOINTS)))
    prior = truth + rs.randn(*truth.shape) * 0.03
    prior_cov = covariances.pack(np.tile(0.06 ** 2 * np.eye(3), (persons, NUM_JOINTS, 1, 1)))
    prior_conf = np.where(rs.uniform(size=(persons, NUM_JOINTS)) < 0.1, 0.0, 0.9)
    return joints, covariances.pack(full), conf, prior, prior_cov, prior_conf


@pytest.mark.parametrize("seed, with_prior", [(0, False), (1, True), (2, True), (3, False)])
def test_means_and_marginals_agree_with_gtsam(seed, with_prior):
    joints, cov, conf, *prior = _random_persons(np.random.RandomState(seed), persons=8)
    args = (joints, cov, conf, *prior) if with_prior else (joints, cov, conf)
    reference = SkeletonModel(iterations=100, tolerance=1e-10).fit(*args)
    batched = BatchedSkeletonModel(iterations=30, tolerance=1e-10).fit(*args)
    assert np.array_equal(reference.conf, batched.conf)
    present = reference.conf > 0
    assert np.abs(batched.joints - reference.joints)[present].max() < 1e-3
    assert not batched.joints[~present].any() and not batched.cov[~present].any()
    ref, got = covariances.unpack(reference.cov[present]), covariances.unpack(batched.cov[present])
    relative = np.linalg.norm(got - ref, axis=(1, 2)) / np.linalg.norm(ref, axis=(1, 2))
    assert relative.max() < 0.03


def test_per_person_bone_lengths_agree_with_gtsam_and_are_fitted():
    """Each person's own bone lengths and sigmas (the tracker's learned ones; here persons 10 % smaller or
    larger than the population): both solvers give the same optimum, and the fitted limbs follow each
    person's lengths rather than the population's."""
    joints, cov, conf, *prior = _random_persons(np.random.RandomState(11), persons=4)
    scale = np.array([0.9, 1.1, 0.9, 1.1])[:, None]
    length = np.array([b.length_m for b in BONES]) * scale
    bones = BoneLengths(length, np.full(length.shape, 0.01))
    reference = SkeletonModel(iterations=100, tolerance=1e-10).fit(joints, cov, conf, *prior, bones=bones)
    batched = BatchedSkeletonModel(iterations=30, tolerance=1e-10).fit(joints, cov, conf, *prior, bones=bones)
    population = BatchedSkeletonModel(iterations=30, tolerance=1e-10).fit(joints, cov, conf, *prior)
    present = reference.conf > 0
    # gtsam ties the virtual points to their joints by a 1 mm factor, the batched solver exactly: with bones
    # of 1 cm that difference shows at the millimetre
    assert np.abs(batched.joints - reference.joints)[present].max() < 2e-3

    ends = [(JOINT_INDEX[a], JOINT_INDEX[b]) for a, b in (("left_knee", "left_ankle"), ("right_hip", "right_knee"),
                                                          ("left_elbow", "left_wrist"))]
    limbs = [next(i for i, b in enumerate(BONES) if (b.parent, b.child) == end) for end in ends]

    def limb_lengths(fitted):
        return np.stack([np.linalg.norm(fitted.joints[:, a] - fitted.joints[:, b], axis=-1) for a, b in ends], axis=1)
    both = np.stack([present[:, a] & present[:, b] for a, b in ends], axis=1)
    own = np.abs(limb_lengths(batched) - length[:, limbs])[both]
    theirs = np.abs(limb_lengths(population) - length[:, limbs])[both]
    assert own.mean() < 0.3 * theirs.mean()
    with pytest.raises(ValueError, match="one row per person"):
        BatchedSkeletonModel().fit(joints, cov, conf, bones=BoneLengths(length[:2], bones.sigma_m[:2]))


def test_default_iterations_are_no_worse_than_gtsams_defaults():
    """With the configured 5 iterations and the same stopping rule both land near the optimum; the batched
    solver's backtracking keeps it at least as close as gtsam's LM (on the product-fused problem this was set
    on; with the default intersection the looser unary factors leave 4.8 mm to gtsam's 4.2 here)."""
    joints, cov, conf, *prior = _random_persons(np.random.RandomState(7), persons=12, noise_m=0.03)
    fusion = dict(motion_fusion="product")
    optimum = SkeletonModel(iterations=100, tolerance=1e-10, **fusion).fit(joints, cov, conf, *prior).joints
    gtsam_error = np.abs(SkeletonModel(**fusion).fit(joints, cov, conf, *prior).joints - optimum).max()
    batched_error = np.abs(BatchedSkeletonModel(**fusion).fit(joints, cov, conf, *prior).joints - optimum).max()
    assert batched_error <= max(gtsam_error, 1e-3)


def test_empty_ghost_and_single_joint_persons():
    model = BatchedSkeletonModel()
    empty = model.fit(np.zeros((0, NUM_JOINTS, 3)), np.zeros((0, NUM_JOINTS, 6)), np.zeros((0, NUM_JOINTS)))
    assert empty.joints.shape == (0, NUM_JOINTS, 3) and empty.cov.shape == (0, NUM_JOINTS, 6)
    joints = np.tile(skeleton(0.0, 0.0), (2, 1, 1))
    cov = np.tile(1e-4 * np.array([1.0, 0, 0, 1, 0, 1]), (2, NUM_JOINTS, 1))
    cov[0] = np.inf  # person 0: no finite covariance, so nothing is measured
    conf = np.ones((2, NUM_JOINTS))
    conf[1, 1:] = 0.0  # person 1: only the nose, so no bone can be used
    out = model.fit(joints, cov, conf)
    assert not out.conf[0].any() and not out.joints[0].any() and not out.cov[0].any()
    assert np.allclose(out.joints[1, 0], joints[1, 0]) and np.allclose(out.cov[1, 0], cov[1, 0])
    assert not out.joints[1, 1:].any() and not out.cov[1, 1:].any()


def test_solver_is_a_config_and_constructor_choice():
    assert isinstance(make_skeleton_model(), BatchedSkeletonModel)
    assert isinstance(make_skeleton_model(solver="gtsam"), SkeletonModel)
    with pytest.raises(ValueError, match="solver is 'ceres': expected one of numpy, gtsam"):
        make_skeleton_model(solver="ceres")
    with pytest.raises(ValueError, match="iterations"):
        BatchedSkeletonModel(iterations=0)
    assert parse_backend_config("calibration: cal.toml\n", "test.yaml", ".")["skeleton_model"]["solver"] == "numpy"
    config = parse_backend_config("calibration: cal.toml\nskeleton_model: {solver: gtsam}\n", "test.yaml", ".")
    assert config["skeleton_model"]["solver"] == "gtsam"
