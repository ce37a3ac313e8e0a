"""The camera model of ``edgepose.proto.camera`` (pinhole with OpenCV distortion) as numba functions for the
backend's kernels. proto stays plain numpy (it runs on the board, where there is no numba); these must give
the same numbers, which tests/test_backend_camera_jit.py checks against proto.camera."""
from .jit import kernel


@kernel
def normalised_to_pixel(x, y, K, dist):
    """Undistorted normalised coordinates x, y -> distorted pixel (u, v) of the camera K (3, 3), dist (5,):
    ``proto.camera.normalised_to_pixels`` for one point, with the same operations in the same order."""
    k1, k2, p1, p2, k3 = dist[0], dist[1], dist[2], dist[3], dist[4]
    xx, yy, xy = x * x, y * y, x * y
    r2 = xx + yy
    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xd = x * radial + 2.0 * p1 * xy + p2 * (r2 + 2.0 * xx)
    yd = y * radial + p1 * (r2 + 2.0 * yy) + 2.0 * p2 * xy
    return K[0, 0] * xd + K[0, 1] * yd + K[0, 2], K[1, 1] * yd + K[1, 2]
