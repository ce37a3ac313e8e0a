"""Camera model against OpenCV: projection, undistortion, Rodrigues, epipolar geometry, validation."""
import cv2
import numpy as np
import pytest
from edgepose.proto.camera import (
    Camera,
    CameraError,
    CameraRig,
    matrix_to_rodrigues,
    normalised_to_pixels,
    pixel_jacobian,
    rodrigues_to_matrix,
)


def random_camera(rng, name="cam", dist_scale=1.0):
    """A camera looking at the origin from ~4 m with random pose and realistic distortion."""
    rvec = rng.uniform(-np.pi, np.pi, 3)
    R = rodrigues_to_matrix(rvec)
    t = np.array([0.0, 0.0, 4.0]) + rng.uniform(-0.5, 0.5, 3)
    K = np.array([[rng.uniform(400, 1200), 0.0, rng.uniform(300, 340)],
                  [0.0, rng.uniform(400, 1200), rng.uniform(220, 260)],
                  [0.0, 0.0, 1.0]])
    dist = dist_scale * np.array([rng.uniform(-0.4, 0.2), rng.uniform(-0.1, 0.2), rng.uniform(-2e-3, 2e-3),
                                  rng.uniform(-2e-3, 2e-3), rng.uniform(-0.05, 0.05)])
    return Camera(name, (640, 480), K, dist, R, t)


@pytest.mark.parametrize("seed", range(5))
def test_project_matches_opencv(seed):
    rng = np.random.RandomState(seed)
    cam = random_camera(rng)
    points = rng.uniform(-1.0, 1.0, (200, 3))
    ours = cam.project(points)
    theirs, _ = cv2.projectPoints(points, cv2.Rodrigues(cam.R)[0], cam.t, cam.K, cam.dist)
    np.testing.assert_allclose(ours, theirs[:, 0], atol=1e-6)
    # Any leading shape.
    np.testing.assert_allclose(cam.project(points.reshape(10, 20, 3)), ours.reshape(10, 20, 2), atol=1e-12)


@pytest.mark.parametrize("seed", range(5))
def test_undistort_inverts_project(seed):
    rng = np.random.RandomState(seed)
    cam = random_camera(rng)
    points = rng.uniform(-1.0, 1.0, (4, 50, 3))
    cam_points = cam.world_to_camera(points)
    normalised = cam_points[..., :2] / cam_points[..., 2:]
    np.testing.assert_allclose(cam.undistort_points(cam.project(points)), normalised, atol=1e-10)


def test_undistort_agrees_with_opencv_on_mild_distortion():
    rng = np.random.RandomState(7)
    cam = random_camera(rng, dist_scale=0.1)
    px = rng.uniform(0, 640, (100, 2))
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-14)
    if hasattr(cv2, "undistortPointsIter"):   # OpenCV 4 (the board's 4.1 has no criteria= on undistortPoints)
        theirs = cv2.undistortPointsIter(px[:, None], cam.K, cam.dist, None, None, criteria)
    else:                                      # OpenCV 5 folded it into undistortPoints
        theirs = cv2.undistortPoints(px[:, None], cam.K, cam.dist, R=None, P=None, criteria=criteria)
    np.testing.assert_allclose(cam.undistort_points(px), theirs[:, 0], atol=1e-9)


def test_rodrigues_matches_opencv():
    rng = np.random.RandomState(3)
    vectors = list(rng.uniform(-3, 3, (50, 3))) + [np.zeros(3), np.array([np.pi, 0, 0]),
                                                   np.array([0, -np.pi, 0]) * 0.9999999,
                                                   np.array([1.0, 2.0, -2.0]) / 3.0 * np.pi]
    for rvec in vectors:
        R = rodrigues_to_matrix(rvec)
        np.testing.assert_allclose(R, cv2.Rodrigues(rvec)[0], atol=1e-9)
        np.testing.assert_allclose(rodrigues_to_matrix(matrix_to_rodrigues(R)), R, atol=1e-6)


def test_projection_matrix_centre_and_masks():
    rng = np.random.RandomState(1)
    cam = random_camera(rng, dist_scale=0.0)
    points = rng.uniform(-1, 1, (30, 3))
    homog = np.hstack([points, np.ones((30, 1))]).dot(cam.projection_matrix.T)
    np.testing.assert_allclose(homog[:, :2] / homog[:, 2:], cam.project(points), atol=1e-9)
    np.testing.assert_allclose(cam.world_to_camera(cam.center), 0.0, atol=1e-12)
    behind = cam.center - 1.0 * cam.R[2]  # one metre behind the optical centre
    assert cam.in_front(points).all() and not cam.in_front(behind)
    px = np.array([[-0.5, -0.5], [639.49, 479.49], [639.5, 0.0], [0.0, -0.51]])
    assert cam.in_image(px).tolist() == [True, True, False, False]


def test_essential_and_fundamental_matrices():
    rng = np.random.RandomState(2)
    rig = CameraRig([random_camera(rng, f"c{i}") for i in range(4)])
    points = rng.uniform(-1, 1, (25, 3))
    normalised = np.stack([c.undistort_points(c.project(points)) for c in rig])  # (C, N, 2)
    homog = np.concatenate([normalised, np.ones((4, 25, 1))], axis=-1)
    E = rig.essential_matrices()
    residual = np.einsum("jna,ijab,inb->ijn", homog, E, homog)
    np.testing.assert_allclose(residual, 0.0, atol=1e-9)
    assert np.abs(E[0, 1]).max() > 0.1 and np.allclose(E[2, 2], 0.0)
    pixels = np.einsum("cab,cnb->cna", np.stack([c.K for c in rig]), homog)
    F = rig.fundamental_matrices()
    residual = np.einsum("jna,ijab,inb->ijn", pixels, F, pixels)
    F_cv, _ = cv2.findFundamentalMat(pixels[0, :, :2], pixels[1, :, :2], cv2.FM_8POINT)
    np.testing.assert_allclose(F[0, 1] / F[0, 1][2, 2], F_cv / F_cv[2, 2], rtol=1e-4, atol=1e-7)
    np.testing.assert_allclose(residual / np.abs(F).max(), 0.0, atol=1e-6)
    P = rig.projection_matrices
    np.testing.assert_allclose(P[3], rig[3].projection_matrix, atol=1e-12)
    assert rig.index("c2") == 2 and rig.names == ["c0", "c1", "c2", "c3"]


def test_rig_methods_match_each_camera():
    rng = np.random.RandomState(5)
    rig = CameraRig([random_camera(rng, f"c{i}") for i in range(3)])
    points = rng.uniform(-1, 1, (7, 5, 3))
    px = rig.project(points)
    assert px.shape == (7, 5, 3, 2)
    for c, cam in enumerate(rig):
        np.testing.assert_allclose(px[..., c, :], cam.project(points), atol=1e-9)
        np.testing.assert_allclose(rig.undistort_points(px)[..., c, :], cam.undistort_points(px[..., c, :]),
                                   atol=1e-12)
        np.testing.assert_array_equal(rig.in_image(px)[..., c], cam.in_image(px[..., c, :]))


@pytest.mark.parametrize("kwargs, words", [
    (dict(size=(640, 0)), "size"),
    (dict(size=(640.5, 480)), "size"),
    (dict(K=np.eye(2)), "K must have shape (3, 3)"),
    (dict(K=[[-500, 0, 320], [0, 500, 240], [0, 0, 1]]), "focal"),
    (dict(K=[[500, 0, 320], [0, 500, 240], [0, 0, 2]]), "upper triangular"),
    (dict(K=[[500, 0, np.nan], [0, 500, 240], [0, 0, 1]]), "finite"),
    (dict(dist=[0.1, 0.0]), "dist"),
    (dict(R=np.diag([1.0, 1.0, -1.0])), "rotation"),
    (dict(R=np.eye(3) * 2.0), "rotation"),
    (dict(t="abc"), "t must be numbers"),
])
def test_validation_names_camera_and_parameter(kwargs, words):
    args = dict(name="left", size=(640, 480), K=[[500, 0, 320], [0, 500, 240], [0, 0, 1]])
    args.update(kwargs)
    with pytest.raises(CameraError) as err:
        Camera(**args)
    assert "'left'" in str(err.value) and words in str(err.value)


def test_rig_validation():
    cam = Camera("a", (10, 10), np.diag([5.0, 5.0, 1.0]))
    with pytest.raises(CameraError, match="unique"):
        CameraRig([cam, cam])
    with pytest.raises(CameraError, match="at least one"):
        CameraRig([])
    with pytest.raises(CameraError, match="no camera named 'b'"):
        CameraRig([cam]).index("b")


def test_pixel_jacobian_matches_finite_differences():
    rng = np.random.RandomState(9)
    rig = CameraRig([random_camera(rng, f"c{i}") for i in range(3)])
    xn = rng.uniform(-0.5, 0.5, (10, 3, 2))
    J = pixel_jacobian(xn, rig.K, rig.dist)
    h = 1e-6
    for a in range(2):
        step = np.zeros(2)
        step[a] = h
        numeric = (normalised_to_pixels(xn + step, rig.K, rig.dist)
                   - normalised_to_pixels(xn - step, rig.K, rig.dist)) / (2 * h)
        np.testing.assert_allclose(J[..., :, a], numeric, rtol=1e-6, atol=1e-4)
