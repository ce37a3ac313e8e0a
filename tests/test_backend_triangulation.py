"""Triangulation on synthetic rigs: the paper method (weighted DLT + UT: OpenCV agreement, Monte Carlo covariance)
and both methods' outlier handling and rejections (the refinement itself: test_backend_triangulation_refined.py)."""
import cv2
import numpy as np
import pytest
from edgepose.backend.covariances import unpack
from edgepose.backend.triangulation import Refinement, triangulate, weighted_dlt
from edgepose.backend.unscented import moments, sigma_points
from edgepose.proto.camera import CameraRig, pixel_jacobian
from helpers_geom import random_people, ring_rig

PAPER = Refinement(method="paper")


def observe(rig, people):
    """Noise-free detections (P, J, C, 2) of people (P, J, 3), with confidence 1 and 1 px^2 covariance."""
    joints = rig.project(people)
    P, J, C = joints.shape[:3]
    return joints, np.ones((P, J, C)), np.tile([1.0, 0.0, 1.0], (P, J, C, 1))


@pytest.mark.parametrize("num_cameras", [2, 3, 5, 16])
def test_noise_free_recovers_truth(num_cameras):
    rng = np.random.RandomState(num_cameras)
    rig = ring_rig(num_cameras, rng)
    people = random_people(3, rng)
    joints, conf, cov = observe(rig, people)
    out = triangulate(rig, joints, conf, np.zeros_like(cov), refinement=PAPER)
    assert out.valid.all() and (out.num_views == num_cameras).all() and out.used.all()
    np.testing.assert_allclose(out.points, people, atol=1e-8)
    np.testing.assert_allclose(out.cov, 0.0, atol=1e-12)
    np.testing.assert_allclose(out.conf, 1.0)
    # With 1 px^2 covariances the UT mean moves off the truth by its second-order bias (largest for 2 views).
    out = triangulate(rig, joints, conf, cov, refinement=PAPER)
    assert np.linalg.norm(out.points - people, axis=-1).max() < 0.01


def test_agrees_with_opencv_triangulate_points():
    rng = np.random.RandomState(11)
    rig = ring_rig(2, rng)
    people = random_people(2, rng)
    joints, conf, cov = observe(rig, people)
    xn = rig.undistort_points(joints).reshape(-1, 2, 2)
    P = rig.normalised_projection_matrices
    homog = cv2.triangulatePoints(P[0], P[1], xn[:, 0].T.copy(), xn[:, 1].T.copy())
    theirs = (homog[:3] / homog[3]).T.reshape(people.shape)
    ours = triangulate(rig, joints, conf, np.zeros_like(cov), refinement=PAPER)
    np.testing.assert_allclose(ours.points, theirs, atol=1e-6)
    # Off the epipolar constraint the weights (confidence / row norm) make a difference of the noise's order.
    noisy = joints + rng.normal(0, 2.0, joints.shape)
    xn = rig.undistort_points(noisy).reshape(-1, 2, 2)
    homog = cv2.triangulatePoints(P[0], P[1], xn[:, 0].T.copy(), xn[:, 1].T.copy())
    theirs = (homog[:3] / homog[3]).T.reshape(people.shape)
    ours = triangulate(rig, noisy, conf, np.zeros_like(cov), outlier_px=1e9, refinement=PAPER)
    difference = np.linalg.norm(ours.points - theirs, axis=-1)
    assert difference.max() < 0.05 and np.median(difference) < 0.01


def test_weighted_dlt_weights():
    rng = np.random.RandomState(3)
    rig = ring_rig(4, rng, distortion=False)
    point = random_people(1, rng)[0, :1]  # (1, 3)
    xn = rig.undistort_points(rig.project(point))
    bad = xn.copy()
    bad[0, 0] += 0.05  # a wrong detection in view 0
    proj = rig.normalised_projection_matrices
    full = np.linalg.norm(weighted_dlt(proj, bad, np.ones((1, 4))) - point)
    low = np.linalg.norm(weighted_dlt(proj, bad, np.array([[0.1, 1.0, 1.0, 1.0]])) - point)
    none = np.linalg.norm(weighted_dlt(proj, bad, np.array([[0.0, 1.0, 1.0, 1.0]])) - point)
    assert none < 1e-9 < low < full


@pytest.mark.parametrize("num_cameras, kappa", [(3, 0.5), (6, 0.5), (4, 2.0)])
def test_ut_covariance_matches_monte_carlo(num_cameras, kappa):
    rng = np.random.RandomState(20 + num_cameras)
    rig = ring_rig(num_cameras, rng)
    point = random_people(1, rng)[0, 9]  # a wrist
    px = rig.project(point)  # (C, 2)
    # Anisotropic, correlated 2D covariances of a few pixels, different per view.
    sx, sy = rng.uniform(2, 6, num_cameras), rng.uniform(2, 6, num_cameras)
    rho = rng.uniform(-0.6, 0.6, num_cameras)
    cov2 = np.stack([sx * sx, rho * sx * sy, sy * sy], axis=-1)
    conf = rng.uniform(0.5, 1.0, num_cameras)
    ut = triangulate(rig, px[None, None], conf[None, None], cov2[None, None], ut_kappa=kappa, refinement=PAPER)
    samples = 20000
    L = np.zeros((num_cameras, 2, 2))
    L[:, 0, 0] = sx
    L[:, 1, 0] = rho * sy
    L[:, 1, 1] = sy * np.sqrt(1 - rho ** 2)
    noisy = px + np.einsum("cab,ncb->nca", L, rng.normal(size=(samples, num_cameras, 2)))
    mc = weighted_dlt(rig.normalised_projection_matrices, rig.undistort_points(noisy), conf)
    mc_cov = np.cov(mc.T)
    ut_cov = unpack(ut.cov[0, 0])
    np.testing.assert_allclose(ut_cov, mc_cov, atol=0.06 * np.abs(mc_cov).max())
    np.testing.assert_allclose(ut.points[0, 0], mc.mean(0), atol=3e-3)
    assert np.all(np.linalg.eigvalsh(ut_cov) > 0)


@pytest.mark.parametrize("method", ["paper", "mahalanobis"])
def test_outlier_view_is_dropped(method):
    rng = np.random.RandomState(5)
    rig = ring_rig(5, rng)
    people = random_people(2, rng)
    joints, conf, cov = observe(rig, people)
    joints[0, 3, 2] += [80.0, -40.0]  # person 0, joint 3: view 2 is far off
    joints[1, 7, [0, 4]] += [[0.0, 60.0], [50.0, 0.0]]  # person 1, joint 7: two bad views
    out = triangulate(rig, joints, conf, cov, outlier_px=20.0, refinement=Refinement(method=method))
    assert out.used[0, 3].tolist() == [True, True, False, True, True]
    assert out.used[1, 7].tolist() == [False, True, True, True, False]
    assert out.num_views[0, 3] == 4 and out.num_views[1, 7] == 3
    assert out.used.sum() == 2 * 17 * 5 - 3
    np.testing.assert_allclose(out.points, people, atol=1e-3)  # the UT mean's bias at 1 px^2 (paper)
    kept = triangulate(rig, joints, conf, cov, outlier_px=1e9, refinement=Refinement(method=method))
    if method == "paper":   # only the pixel threshold drops views
        assert kept.used.all() and np.linalg.norm(kept.points[0, 3] - people[0, 3]) > 0.01
    else:                   # the Mahalanobis gate drops them on its own
        assert (kept.used == out.used).all()
        np.testing.assert_allclose(kept.points, people, atol=1e-9)


@pytest.mark.parametrize("method", ["paper", "mahalanobis"])
def test_missing_views_and_rejections(method):
    rng = np.random.RandomState(6)
    rig = ring_rig(3, rng)
    people = random_people(1, rng)
    joints, conf, cov = observe(rig, people)
    conf[0, 0, 1:] = 0.0  # nose seen once: not triangulable
    conf[0, 1, 0] = 0.2  # below min_conf: two views to triangulate from (the refinement adds the third)
    joints[0, 2, 0] = np.nan  # a non-finite detection is not a view
    conf[0, 3, 2] = 0.0
    joints[0, 3, 1] += [0.0, 90.0]  # two views that disagree: rejected
    cov[0, 4, 1] = np.inf
    conf[0, 5, :2] = 0.2  # one confident view and two weak ones: not triangulated
    out = triangulate(rig, joints, conf, cov, outlier_px=25.0, refinement=Refinement(method=method))
    assert out.valid[0].tolist() == [False, True, True, False, True, False] + [True] * 11
    assert out.num_views[0, :5].tolist() == [0, 3 if method == "mahalanobis" else 2, 2, 0, 2]
    assert np.isnan(out.points[0, [0, 3]]).all() and np.isnan(out.cov[0, [0, 3]]).all()
    assert (out.conf[0, [0, 3]] == 0).all() and not out.used[0, [0, 3]].any()
    np.testing.assert_allclose(out.points[0, out.valid[0]], people[0, out.valid[0]], atol=1e-4)
    assert np.isfinite(out.cov[0, out.valid[0]]).all()
    three = triangulate(rig, joints, conf, cov, min_views=3, refinement=Refinement(method=method))
    assert three.valid[0].sum() == (12 if method == "mahalanobis" else 11)


@pytest.mark.parametrize("method", ["paper", "mahalanobis"])
def test_point_behind_a_camera_is_rejected(method):
    rng = np.random.RandomState(8)
    rig = ring_rig(2, rng, distortion=False)
    point = rig[0].center - 1.0 * rig[0].R[2]  # one metre behind camera 0, in front of camera 1
    assert rig[1].in_front(point) and not rig[0].in_front(point)
    joints = rig.project(point)[None, None]  # the projection through the division by a negative depth
    out = triangulate(rig, joints, np.ones((1, 1, 2)), np.zeros((1, 1, 2, 3)), outlier_px=1e9,
                      refinement=Refinement(method=method))
    assert not out.valid.any()


def test_empty_and_bad_shapes():
    rig = ring_rig(3, np.random.RandomState(0))
    out = triangulate(rig, np.zeros((0, 17, 3, 2)), np.zeros((0, 17, 3)), np.zeros((0, 17, 3, 3)))
    assert out.points.shape == (0, 17, 3) and out.cov.shape == (0, 17, 6) and out.used.shape == (0, 17, 3)
    with pytest.raises(ValueError, match="expected joints"):
        triangulate(rig, np.zeros((1, 17, 2, 2)), np.zeros((1, 17, 2)), np.zeros((1, 17, 2, 3)))
    with pytest.raises(ValueError, match="robust_loss one of"):
        triangulate(rig, np.zeros((1, 17, 3, 2)), np.zeros((1, 17, 3)), np.zeros((1, 17, 3, 3)),
                    refinement=Refinement(robust_loss="tukey"))
    with pytest.raises(ValueError, match="gate"):
        triangulate(rig, np.zeros((1, 17, 3, 2)), np.zeros((1, 17, 3)), np.zeros((1, 17, 3, 3)),
                    refinement=Refinement(gate=0.0))
    with pytest.raises(ValueError, match="min_views"):
        triangulate(rig, np.zeros((1, 17, 3, 2)), np.zeros((1, 17, 3)), np.zeros((1, 17, 3, 3)), min_views=1)
    assert isinstance(rig, CameraRig)


def lstsq_dlt(proj, xn, weights):
    """The weighted inhomogeneous DLT of one point by least squares: rows u p3 - pk scaled by weight / |row|."""
    rows = (xn[:, :, None] * proj[:, 2:3] - proj[:, :2]).reshape(-1, 4)  # (2 C, 4): x, y rows per view
    rows *= (np.repeat(weights, 2) / np.linalg.norm(rows, axis=1))[:, None]
    return np.linalg.lstsq(rows[:, :3], -rows[:, 3], rcond=None)[0]


@pytest.mark.parametrize("seed", range(4))
def test_matches_least_squares_and_stacked_unscented_transform(seed):
    """Random rigs, noise, weights and correlated covariances: the points and covariances are those of the
    textbook formulation, the UT of the whole stacked measurement (unscented.sigma_points) through a
    least-squares DLT per sigma point."""
    rng = np.random.RandomState(40 + seed)
    C = [2, 3, 7, 16][seed]
    rig = ring_rig(C, rng)
    people = random_people(2, rng)
    joints = rig.project(people) + rng.normal(0, 2.0, (2, 17, C, 2))
    conf = rng.uniform(0.4, 1.0, (2, 17, C))
    s = rng.uniform(1.0, 4.0, (2, 17, C, 2))
    rho = rng.uniform(-0.5, 0.5, (2, 17, C))
    cov = np.stack([s[..., 0] ** 2, rho * s[..., 0] * s[..., 1], s[..., 1] ** 2], axis=-1)
    kappa = 0.5 + seed
    out = triangulate(rig, joints, conf, cov, outlier_px=1e9, ut_kappa=kappa, refinement=PAPER)
    assert out.valid.all()
    proj = rig.normalised_projection_matrices
    for p, j in [(0, 0), (1, 9), (0, 16)]:
        xn = rig.undistort_points(joints[p, j])
        inverse = np.linalg.inv(pixel_jacobian(xn, rig.K, rig.dist))
        blocks = np.einsum("cab,cbd,ced->cae", inverse, unpack(cov[p, j]), inverse)
        stacked = np.zeros((2 * C, 2 * C))
        for c in range(C):
            stacked[2 * c:2 * c + 2, 2 * c:2 * c + 2] = blocks[c]
        points, weights = sigma_points(xn.ravel(), stacked, kappa)
        mean, covariance = moments(np.array([lstsq_dlt(proj, z.reshape(C, 2), conf[p, j]) for z in points]), weights)
        np.testing.assert_allclose(out.points[p, j], mean, rtol=0, atol=1e-9)
        np.testing.assert_allclose(unpack(out.cov[p, j]), covariance, rtol=0, atol=1e-9 * np.abs(covariance).max())
        assert np.linalg.norm(lstsq_dlt(proj, xn, conf[p, j]) - people[p, j]) < 0.15  # 2 px noise, 2-16 views
