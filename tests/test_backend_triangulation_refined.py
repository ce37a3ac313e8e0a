"""The refined triangulation (method mahalanobis): the minimum of the robust Mahalanobis reprojection cost
(against scipy's least_squares on the same cost), its view gate, its covariance (against Monte Carlo) and its
accuracy beside the paper's weighted DLT on truth with anisotropic, depth-dependent noise."""
import numpy as np
import pytest
from edgepose.backend.covariances import unpack
from edgepose.backend.synthetic import look_at, walking_persons
from edgepose.backend.synthetic import ring_rig as synthetic_ring
from edgepose.backend.triangulation import Refinement, triangulate
from edgepose.proto.camera import CameraRig
from helpers_geom import random_people, ring_rig
from scipy.optimize import least_squares

PAPER = Refinement(method="paper")


def robust(d2, loss, scale):
    """rho of squared Mahalanobis distances, written from the definitions (Huber, Cauchy)."""
    if loss == "huber":
        d = np.sqrt(d2)
        return np.where(d <= scale, d2, 2 * scale * d - scale ** 2)
    if loss == "cauchy":
        return scale ** 2 * np.log1p(d2 / scale ** 2)
    return d2


def information(cov, floor_px):
    """Inverses (C, 2, 2) of the packed 2D covariances (C, 3) plus the floor's variance."""
    return np.linalg.inv(unpack(cov) + floor_px ** 2 * np.eye(2))


def cost(rig, uv, cov, X, loss, settings):
    """The robust Mahalanobis cost of point X against detections uv (C, 2) with covariances cov (C, 3)."""
    r = rig.project(X) - uv
    d2 = np.einsum("ca,cab,cb->c", r, information(cov, settings.sigma_floor_px), r)
    return robust(d2, loss, settings.robust_scale).sum()


def brute_force(rig, uv, cov, start, loss, scale, floor_px):
    """The point minimising sum_c rho(r_c^T S_c^-1 r_c) by scipy's least_squares: residuals per view
    sqrt(rho(d2) / d2) W^(1/2) r, whose squares sum to the cost, numeric Jacobian."""
    roots = np.linalg.cholesky(information(cov, floor_px))     # W = L L^T, |L^T r|^2 = r^T W r

    def residuals(X):
        white = np.einsum("cba,cb->ca", roots, rig.project(X) - uv)
        d2 = np.maximum((white ** 2).sum(-1), 1e-300)
        return (white * np.sqrt(robust(d2, loss, scale) / d2)[:, None]).ravel()
    return least_squares(residuals, start, method="lm", xtol=1e-15, ftol=1e-15, gtol=1e-15).x


def anisotropic_cov(rng, shape, low, high):
    """Random correlated 2D covariances (shape + (3,)) with standard deviations in [low, high] px."""
    s = rng.uniform(low, high, shape + (2,))
    rho = rng.uniform(-0.7, 0.7, shape)
    return np.stack([s[..., 0] ** 2, rho * s[..., 0] * s[..., 1], s[..., 1] ** 2], axis=-1)


def sample(rng, cov, count=None):
    """Gaussian 2D noise with packed covariances cov (..., 3), `count` draws each (leading axis) or one."""
    L = np.linalg.cholesky(unpack(cov))
    shape = cov.shape[:-1] + (2,) if count is None else (count,) + cov.shape[:-1] + (2,)
    return np.einsum("...ab,...b->...a", L, rng.normal(size=shape))


@pytest.mark.parametrize("loss", ["none", "huber", "cauchy"])
def test_matches_brute_force_minimiser(loss):
    rng = np.random.RandomState({"none": 1, "huber": 2, "cauchy": 3}[loss])
    settings = Refinement(robust_loss=loss, robust_scale=1.5, gate=1e6, iterations=100, tolerance_m=1e-12)
    for C in (2, 3, 6, 11):
        rig = ring_rig(C, rng)
        people = random_people(2, rng)
        cov = anisotropic_cov(rng, (2, 17, C), 1.0, 5.0)
        joints = rig.project(people) + sample(rng, cov)
        joints[0, 5, 0] += [25.0, -15.0]     # one view far off: the robust losses discount it
        out = triangulate(rig, joints, np.ones((2, 17, C)), cov, outlier_px=1e9, refinement=settings)
        assert out.valid.all() and out.used.all()
        for p, j in [(0, 0), (0, 5), (1, 9), (1, 16)]:
            theirs = brute_force(rig, joints[p, j], cov[p, j], people[p, j], loss, settings.robust_scale,
                                 settings.sigma_floor_px)
            # a micrometre: two views with one in Huber's linear part leave a valley flat to rounding
            np.testing.assert_allclose(out.points[p, j], theirs, rtol=0, atol=1e-6)
            ours, best = (cost(rig, joints[p, j], cov[p, j], X, loss, settings) for X in (out.points[p, j], theirs))
            assert ours <= best * (1 + 1e-12)


def test_clean_detections_are_exact():
    """No noise: the refined points are the truth (the paper method's UT mean is biased by the 2D covariances)."""
    for cameras, rig in [(4, CameraRig(synthetic_ring(4))), (16, CameraRig(synthetic_ring(16, radius_m=8.0))),
                         (5, ring_rig(5, np.random.RandomState(4)))]:
        truth = walking_persons(3, 1, seed=cameras)[0]
        joints = rig.project(truth)
        cov = np.tile([9.0, 2.0, 4.0], joints.shape[:3] + (1,))
        out = triangulate(rig, joints, np.ones(joints.shape[:3]), cov)
        assert out.valid.all() and out.used.all()
        assert np.linalg.norm(out.points - truth, axis=-1).max() < 1e-3   # in fact at rounding level
        np.testing.assert_allclose(out.points, truth, atol=1e-9)


def far_room(rng, cameras=8, persons=4):
    """A large ring (12 m radius, 3 m high) with persons spread over the floor: each sees them at 4-20 m."""
    rig = CameraRig(synthetic_ring(cameras, radius_m=12.0, height_m=3.0, size=(1280, 960), focal_px=900.0))
    truth = walking_persons(persons, 1, area_m=12.0, seed=int(rng.randint(1000)))[0]
    return rig, truth


def depth_noise(rng, rig, truth, px_per_m=0.6):
    """Anisotropic 2D covariances whose sigmas grow with the joint's depth (sigma = px_per_m x depth, the
    minor axis a third of it, random orientation), and detections drawn from them."""
    depth = rig.world_to_camera(truth)[..., 2]                      # (P, J, C)
    major = px_per_m * depth
    angle = rng.uniform(0, np.pi, depth.shape)
    c, s = np.cos(angle), np.sin(angle)
    a, b = major ** 2, (major / 3) ** 2
    cov = np.stack([a * c * c + b * s * s, (a - b) * c * s, a * s * s + b * c * c], axis=-1)
    return rig.project(truth) + sample(rng, cov), cov


def test_beats_paper_on_anisotropic_depth_dependent_noise():
    rng = np.random.RandomState(7)
    errors = {"paper": [], "mahalanobis": []}
    for _ in range(20):
        rig, truth = far_room(rng)
        joints, cov = depth_noise(rng, rig, truth)
        conf = np.full(joints.shape[:3], 0.9)
        for method in errors:
            out = triangulate(rig, joints, conf, cov, outlier_px=1e9, refinement=Refinement(method=method))
            assert out.valid.all()
            errors[method].append(np.linalg.norm(out.points - truth, axis=-1))
    paper, ours = (np.mean(errors[m]) for m in ("paper", "mahalanobis"))
    assert ours < 0.7 * paper, (ours, paper)


def test_far_view_pulls_less():
    """Three views at 4 m and one at 20 m, whose pixel noise (and covariance) is five times as large: the
    refined point weighs the far view by its covariance, the paper's DLT as one more view."""
    rng = np.random.RandomState(9)
    near = [look_at(f"near{i}", (4 * np.cos(a), 4 * np.sin(a), 2.5), (0, 0, 1.0), size=(1280, 960), focal_px=900.0)
            for i, a in enumerate([0.0, 2.1, 4.2])]
    rig = CameraRig(near + [look_at("far", (14.0, 14.0, 3.0), (0, 0, 1.0), size=(1280, 960), focal_px=900.0)])
    truth = walking_persons(1, 1, area_m=1.0, seed=3)[0]
    sigma = np.array([2.0, 2.0, 2.0, 10.0])
    cov = np.zeros((1, 17, 4, 3))
    cov[..., 0], cov[..., 2] = sigma ** 2, sigma ** 2
    errors = {"paper": [], "mahalanobis": []}
    for _ in range(300):
        joints = rig.project(truth) + rng.normal(size=(1, 17, 4, 2)) * sigma[:, None]
        for method in errors:
            out = triangulate(rig, joints, np.ones((1, 17, 4)), cov, outlier_px=1e9,
                              refinement=Refinement(method=method))
            errors[method].append(np.linalg.norm(out.points - truth, axis=-1))
    paper, ours = (np.mean(errors[m]) for m in ("paper", "mahalanobis"))
    assert ours < 0.8 * paper, (ours, paper)


@pytest.mark.parametrize("loss", ["huber", "cauchy", "none"])
def test_inconsistent_view_is_gated_out(loss):
    rng = np.random.RandomState(12)
    rig = ring_rig(6, rng)
    people = random_people(2, rng)
    cov = np.tile([4.0, 0.0, 4.0], (2, 17, 6, 1))
    joints = rig.project(people) + rng.normal(0, 2.0, (2, 17, 6, 2))
    joints[0, 9, 3] += [0.0, 28.0]       # 14 sigma off, under the pixel threshold
    joints[1, 2, [1, 4]] += [[40.0, 0.0], [-30.0, 30.0]]
    out = triangulate(rig, joints, np.ones((2, 17, 6)), cov, refinement=Refinement(robust_loss=loss))
    assert out.valid.all()
    assert out.used[0, 9].tolist() == [True, True, True, False, True, True]
    assert out.used[1, 2].tolist() == [True, False, True, True, False, True]
    assert out.used.sum() == 2 * 17 * 6 - 3
    clean = joints.copy()
    clean[0, 9, 3], clean[1, 2, [1, 4]] = np.nan, np.nan     # the same joints without those views
    reference = triangulate(rig, clean, np.ones((2, 17, 6)), cov, refinement=Refinement(robust_loss=loss))
    np.testing.assert_allclose(out.points, reference.points, atol=Refinement().tolerance_m)
    # Two views that disagree beyond the gate: no view dropped (two are kept), the joint rejected; with the
    # gate and the pixel threshold out of reach, both views make it.
    two = joints[:, :, :2].copy()
    two[0, 0, 1] += [0.0, 80.0]
    rig2 = CameraRig(list(rig)[:2])
    for outlier_px in (30.0, 1e9):
        out = triangulate(rig2, two, np.ones((2, 17, 2)), cov[:, :, :2], outlier_px=outlier_px,
                          refinement=Refinement(robust_loss=loss))
        assert not out.valid[0, 0] and out.valid.sum() == 2 * 17 - 1 and out.used[out.valid].all()
    kept = triangulate(rig2, two, np.ones((2, 17, 2)), cov[:, :, :2], outlier_px=1e9,
                       refinement=Refinement(robust_loss=loss, gate=1e6))
    assert kept.valid.all() and kept.used.all()


@pytest.mark.parametrize("num_cameras, sigma_px, loss", [(2, 3.0, "none"), (3, 4.0, "huber"), (6, 6.0, "huber"),
                                                        (4, 3.0, "cauchy")])
def test_covariance_matches_monte_carlo(num_cameras, sigma_px, loss):
    """The inverse Gauss-Newton information matrix (without the residual scaling, tested below) against the
    spread of the refined points over noise draws, and the normalised estimation error squared (chi-square,
    3 degrees of freedom: mean 3)."""
    rng = np.random.RandomState(30 + num_cameras)
    rig = ring_rig(num_cameras, rng)
    point = random_people(1, rng)[0, 9]
    cov = anisotropic_cov(rng, (num_cameras,), sigma_px / 2, sigma_px)
    samples = 4000
    detections = rig.project(point) + sample(rng, cov, samples)          # (N, C, 2)
    settings = Refinement(robust_loss=loss, gate=1e6, residual_scale=False)
    out = triangulate(rig, detections[:, None], np.ones((samples, 1, num_cameras)),
                      np.broadcast_to(cov, (samples, 1, num_cameras, 3)), outlier_px=1e9, refinement=settings)
    assert out.valid.all()
    points = out.points[:, 0]
    predicted = unpack(triangulate(rig, rig.project(point)[None, None], np.ones((1, 1, num_cameras)), cov[None, None],
                                   refinement=settings).cov[0, 0])
    empirical = np.cov(points.T)
    # Huber and Cauchy lose a little efficiency on Gaussian noise (a few per cent), inside the tolerance
    np.testing.assert_allclose(predicted, empirical, atol=0.12 * np.abs(empirical).max())
    error = points - point
    nees = np.einsum("na,nab,nb->n", error, np.linalg.inv(unpack(out.cov[:, 0])), error)
    assert 2.7 < nees.mean() < 3.4, nees.mean()
    assert np.linalg.norm(points.mean(0) - point) < 0.1 * np.sqrt(np.trace(empirical))


def _person_draws(rng, rig, draws, sigma_px, true_sigma_px):
    """One person's 17 joints seen by every camera of the rig, `draws` noise draws of true_sigma_px per axis,
    triangulated with covariances claiming sigma_px: the truth (17, 3) and the results."""
    person = random_people(1, rng)[0]
    C = len(rig)
    uv = rig.project(person) + true_sigma_px * rng.normal(size=(draws, 17, C, 2))
    cov = np.zeros((draws, 17, C, 3))
    cov[..., 0] = cov[..., 2] = sigma_px ** 2
    return person, triangulate(rig, uv, np.ones((draws, 17, C)), cov, outlier_px=1e9,
                               refinement=Refinement(robust_loss="none", gate=1e6, sigma_floor_px=1e-3))


def test_residual_scale_makes_the_covariances_follow_the_actual_noise():
    """Each person's covariances x the a-posteriori variance factor: with the claimed sigma right the NEES stays
    about 3; claimed 3x too large (or too small) the information matrix alone is off by 9x (NEES 0.33 or 27),
    the scaled one near 3 (the prior of factor 1 keeps a little of the claim); exact detections shrink it to
    nu / (nu + dof)."""
    rng = np.random.RandomState(5)
    rig = ring_rig(4, rng)
    for claimed, actual in ((3.0, 3.0), (9.0, 3.0), (1.0, 3.0)):
        person, out = _person_draws(rng, rig, 300, claimed, actual)
        error = out.points - person
        nees = np.einsum("nja,njab,njb->nj", error, np.linalg.inv(unpack(out.cov)), error)
        assert 2.3 < nees.mean() < 3.4, (claimed, actual, nees.mean())
    person, exact = _person_draws(rng, rig, 1, 3.0, 0.0)
    plain = triangulate(rig, rig.project(person)[None], np.ones((1, 17, 4)), np.full((1, 17, 4, 3), [9.0, 0, 9.0]),
                        refinement=Refinement(residual_scale=False, sigma_floor_px=1e-3))
    dof = 17 * (2 * 4 - 3)
    np.testing.assert_allclose(exact.cov, plain.cov * 2.0 / (2.0 + dof), rtol=1e-3)
    with pytest.raises(ValueError, match="residual_prior_dof"):
        Refinement(residual_prior_dof=0.0).checked()


def test_sigma_floor_and_degenerate_covariances():
    """Zero and non-positive-definite 2D covariances are floored, not rejected; the floor sets the spread."""
    rng = np.random.RandomState(14)
    rig = ring_rig(3, rng)
    people = random_people(1, rng)
    joints = rig.project(people)
    cov = np.zeros((1, 17, 3, 3))
    cov[0, 3, 1] = [1.0, 5.0, 1.0]       # not positive semi-definite: clipped
    small = triangulate(rig, joints, np.ones((1, 17, 3)), cov, refinement=Refinement(sigma_floor_px=0.5))
    large = triangulate(rig, joints, np.ones((1, 17, 3)), cov, refinement=Refinement(sigma_floor_px=2.0))
    assert small.valid.all() and large.valid.all()
    np.testing.assert_allclose(small.points, people[..., :], atol=1e-9)
    np.testing.assert_allclose(large.cov[0, [0, 5]], 16.0 * small.cov[0, [0, 5]], rtol=1e-6)
    assert np.all(np.linalg.eigvalsh(unpack(small.cov[0])) > 0)


def test_view_beyond_outlier_px_is_dropped_even_within_the_gate():
    """A view whose covariance is wide (20 px) lies 3 sigmas but 60 px off: the pixel threshold drops it."""
    rng = np.random.RandomState(15)
    rig = ring_rig(4, rng)
    people = random_people(1, rng)
    joints = rig.project(people)
    cov = np.tile([4.0, 0.0, 4.0], (1, 17, 4, 1))
    joints[0, 11, 2] += [0.0, 60.0]
    cov[0, 11, 2] = [400.0, 0.0, 400.0]
    out = triangulate(rig, joints, np.ones((1, 17, 4)), cov, outlier_px=30.0)
    assert out.used[0, 11].tolist() == [True, True, False, True] and out.used.sum() == 17 * 4 - 1
    np.testing.assert_allclose(out.points, people, atol=1e-6)
    kept = triangulate(rig, joints, np.ones((1, 17, 4)), cov, outlier_px=1e9)
    assert kept.used.all() and np.linalg.norm(kept.points[0, 11] - people[0, 11]) > 1e-3


def test_weak_views_refine_the_joints_the_confident_views_triangulate():
    """On the realistic simulator (a big room: far persons are seen at low confidence by most cameras), with
    ground-truth association and the backend's noise model: the views below association.min_conf joining
    the refinement lower the error against the truth, and they make no joint of their own."""
    from edgepose.backend.noise_model import default_noise_model, person_size_px
    from edgepose.sim.oracle import truth_views
    from edgepose.sim.rigs import make_rig
    from edgepose.sim.scene import simulate

    rig = make_rig("large_room")
    scene = simulate(rig.area, persons=4, seconds=4.0, fps=10.0, seed=2)
    views = truth_views(rig.cameras, scene, seed=2)
    T, P, J, C = views.conf.shape
    uv, conf = views.uv.reshape(T * P, J, C, 2), views.conf.reshape(T * P, J, C)
    size = person_size_px(np.moveaxis(uv, 2, 1).reshape(-1, J, 2), np.moveaxis(conf > 0, 2, 1).reshape(-1, J))
    sigma = default_noise_model().sigma_px(conf, size.reshape(T * P, 1, C))
    cov = np.stack([sigma ** 2, np.zeros_like(sigma), sigma ** 2], axis=-1)
    weak = (conf > 0.05) & (conf <= 0.3)
    assert weak.mean() > 0.05
    truth = scene.joints.reshape(T * P, J, 3)
    out = {w: triangulate(rig.cameras, uv, conf, cov, min_conf=0.3, refinement=Refinement(weak_min_conf=w))
           for w in (0.05, 1.0)}
    with_weak, without = out[0.05], out[1.0]
    both = with_weak.valid & without.valid
    error = {w: np.linalg.norm(o.points - truth, axis=-1)[both].mean() for w, o in out.items()}
    assert error[0.05] < 0.97 * error[1.0]
    assert (with_weak.used & weak).any() and not (without.used & weak).any()
    # Which joints exist is the confident views' call: a joint with fewer than two of them stays out.
    confident = ((conf > 0.3).sum(axis=-1) >= 2)
    assert not (with_weak.valid & ~confident).any()
    assert abs(with_weak.valid.sum() - without.valid.sum()) <= 0.01 * without.valid.sum()
