"""The backend's compiled camera model (backend.camera_kernels) against proto.camera, its numpy reference."""
import numpy as np
import pytest
from edgepose.backend import camera_kernels as ck
from edgepose.proto.camera import distort, normalised_to_pixels, pixel_jacobian, undistort_points
from test_proto_camera import random_camera


@pytest.mark.parametrize("seed", range(3))
def test_camera_kernels_match_proto_camera(seed):
    rng = np.random.RandomState(seed)
    cam = random_camera(rng, dist_scale=[1.0, 2.0, 0.0][seed])  # strong distortion, and none
    K, dist = cam.K, cam.dist
    xn = rng.uniform(-0.6, 0.6, (300, 2))
    px = normalised_to_pixels(xn, K, dist)
    xd, jac = distort(xn, dist), pixel_jacobian(xn, K, dist)
    for i in range(len(xn)):
        x, y = xn[i]
        ours = ck.distortion(x, y, dist)
        np.testing.assert_allclose(ours[:2], xd[i], rtol=1e-15, atol=1e-15)
        # the symmetric entries, from the pixel Jacobian with skew and focal lengths divided out
        fy = K[1, 1]
        np.testing.assert_allclose([ours[3], ours[4]], jac[i, 1] / fy, rtol=1e-13, atol=1e-14)
        np.testing.assert_allclose(ck.to_pixels(x, y, K, dist), px[i], rtol=1e-15, atol=1e-9)
        a, b, c, d = ck.inverse_pixel_jacobian(x, y, K, dist)
        np.testing.assert_allclose([[a, b], [c, d]], np.linalg.inv(jac[i]), rtol=1e-12, atol=1e-15)
    back = undistort_points(px, K, dist)
    ours = np.array([ck.undistort(u, v, K, dist) for u, v in px])
    np.testing.assert_allclose(ours, back, rtol=0, atol=1e-11)
    np.testing.assert_allclose(ours, xn, rtol=0, atol=1e-11)


def test_reprojection_error_matches_project():
    rng = np.random.RandomState(7)
    cam = random_camera(rng)
    proj = np.concatenate([cam.R, cam.t[:, None]], axis=1)
    points = rng.uniform(-1.0, 1.0, (100, 3))
    detections = cam.project(points) + rng.normal(0, 5.0, (100, 2))
    expected = np.linalg.norm(cam.project(points) - detections, axis=-1)
    ours = [ck.reprojection_error(*p, proj, cam.K, cam.dist, *q) for p, q in zip(points, detections)]
    np.testing.assert_allclose(ours, expected, rtol=1e-12)
    np.testing.assert_allclose([ck.camera_point(*p, proj) for p in points], cam.world_to_camera(points), rtol=1e-15,
                               atol=1e-15)


def test_project_with_jacobian_matches_project_and_finite_differences():
    rng = np.random.RandomState(8)
    cam = random_camera(rng)
    proj = np.concatenate([cam.R, cam.t[:, None]], axis=1)
    points = cam.center + 3.0 * cam.R[2] + rng.uniform(-1.0, 1.0, (50, 3))  # in front of the camera
    h = 1e-6
    for point in points:
        u, v, *jac, depth = ck.project_with_jacobian(*point, proj, cam.K, cam.dist)
        np.testing.assert_allclose([u, v], cam.project(point), rtol=1e-12)
        assert depth == pytest.approx(cam.world_to_camera(point)[2], rel=1e-12)
        numeric = np.stack([(cam.project(point + h * e) - cam.project(point - h * e)) / (2 * h) for e in np.eye(3)],
                           axis=1)
        np.testing.assert_allclose(np.reshape(jac, (2, 3)), numeric, rtol=1e-5, atol=1e-4)
