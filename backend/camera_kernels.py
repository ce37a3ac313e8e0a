"""The camera model of ``edgepose.proto.camera`` (OpenCV distortion k1, k2, p1, p2, k3) as compiled scalar
functions, for the association and triangulation kernels that loop over single points.

``proto.camera`` is the reference (numpy only: it also runs on the boards, which have no numba); these follow
its arithmetic operation by operation and are tested against it (tests/test_backend_camera_kernels.py).
K (3, 3) and dist (5,) are one camera's. The kernels that call these compile them in; ``jit`` keys the
cache by all kernel modules' sources, so a change here recompiles its callers.
"""
import math

from .jit import kernel


@kernel
def distortion(x: float, y: float, dist) -> tuple:
    """Distorted (xd, yd) of the undistorted normalised point (x, y), and the symmetric Jacobian entries
    (dxd/dx, dxd/dy = dyd/dx, dyd/dy): ``proto.camera._distortion``."""
    k1, k2, p1, p2, k3 = dist[0], dist[1], dist[2], dist[3], dist[4]
    xx, yy, xy = x * x, y * y, x * y
    r2 = xx + yy
    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xd = x * radial + 2.0 * p1 * xy + p2 * (r2 + 2.0 * xx)
    yd = y * radial + p1 * (r2 + 2.0 * yy) + 2.0 * p2 * xy
    dradial = 2.0 * (k1 + r2 * (2.0 * k2 + 3.0 * k3 * r2))
    return (xd, yd, radial + xx * dradial + 2.0 * p1 * y + 6.0 * p2 * x, xy * dradial + 2.0 * p1 * x + 2.0 * p2 * y,
            radial + yy * dradial + 6.0 * p1 * y + 2.0 * p2 * x)


@kernel
def undistort(u: float, v: float, K, dist, iterations: int = 20, tolerance: float = 1e-12) -> tuple:
    """Distorted pixel (u, v) -> undistorted normalised (x, y): ``proto.camera.undistort_points``' Newton
    iteration, stopped per point (the numpy version stops when every point of the batch has converged, so
    a point can get one more step there: the two agree to the tolerance, 1e-12 normalised)."""
    ty = (v - K[1, 2]) / K[1, 1]
    tx = (u - K[0, 2] - K[0, 1] * ty) / K[0, 0]
    x, y = tx, ty
    for _ in range(iterations):
        xd, yd, jxx, jxy, jyy = distortion(x, y, dist)
        rx, ry = xd - tx, yd - ty
        if not (abs(rx) > tolerance or abs(ry) > tolerance):
            break
        det = jxx * jyy - jxy * jxy
        if abs(det) < 1e-12:
            det = 1e-12
        x, y = x - (jyy * rx - jxy * ry) / det, y - (jxx * ry - jxy * rx) / det
    return x, y


@kernel
def to_pixels(x: float, y: float, K, dist) -> tuple:
    """Undistorted normalised (x, y) -> distorted pixel (u, v): ``proto.camera.normalised_to_pixels``."""
    xd, yd, _, _, _ = distortion(x, y, dist)
    return K[0, 0] * xd + K[0, 1] * yd + K[0, 2], K[1, 1] * yd + K[1, 2]


@kernel
def inverse_pixel_jacobian(x: float, y: float, K, dist) -> tuple:
    """Entries (a, b, c, d) of A = J^-1 = [[a, b], [c, d]], J the Jacobian of the distorted pixel with respect
    to the normalised point (x, y) (``proto.camera.pixel_jacobian``): A carries pixel covariances into
    normalised coordinates, A S A^T."""
    _, _, jxx, jxy, jyy = distortion(x, y, dist)
    fx, s, fy = K[0, 0], K[0, 1], K[1, 1]
    j00, j01, j10, j11 = fx * jxx + s * jxy, fx * jxy + s * jyy, fy * jxy, fy * jyy
    inv_det = 1.0 / (j00 * j11 - j01 * j10)
    return j11 * inv_det, -j01 * inv_det, -j10 * inv_det, j00 * inv_det


@kernel
def camera_point(X0: float, X1: float, X2: float, proj) -> tuple:
    """World point -> camera frame, proj (3, 4) = [R | t] (``CameraRig.world_to_camera``)."""
    return (proj[0, 0] * X0 + proj[0, 1] * X1 + proj[0, 2] * X2 + proj[0, 3],
            proj[1, 0] * X0 + proj[1, 1] * X1 + proj[1, 2] * X2 + proj[1, 3],
            proj[2, 0] * X0 + proj[2, 1] * X1 + proj[2, 2] * X2 + proj[2, 3])


@kernel
def reprojection_error(X0: float, X1: float, X2: float, proj, K, dist, u: float, v: float) -> float:
    """Pixel distance between the world point's projection (``CameraRig.project``, through the division by
    depth also behind the camera) and the detection (u, v)."""
    c0, c1, c2 = camera_point(X0, X1, X2, proj)
    pu, pv = to_pixels(c0 / c2, c1 / c2, K, dist)
    du, dv = pu - u, pv - v
    return math.sqrt(du * du + dv * dv)


@kernel
def project_with_jacobian(X0: float, X1: float, X2: float, proj, K, dist) -> tuple:
    """Distorted pixel (u, v) of the world point (``CameraRig.project``) and the 2 x 3 Jacobian of (u, v) with
    respect to the point, row by row (du/dX0, du/dX1, du/dX2, dv/dX0, dv/dX1, dv/dX2): pixel Jacobian of the
    normalised point (``proto.camera.pixel_jacobian``) x that of the division by depth x R. The depth comes
    last (for the caller's in-front check)."""
    c0, c1, c2 = camera_point(X0, X1, X2, proj)
    x, y = c0 / c2, c1 / c2
    xd, yd, jxx, jxy, jyy = distortion(x, y, dist)
    fx, s, fy = K[0, 0], K[0, 1], K[1, 1]
    p00, p01, p10, p11 = fx * jxx + s * jxy, fx * jxy + s * jyy, fy * jxy, fy * jyy
    inv_depth = 1.0 / c2
    a0, a1, a2 = ((proj[0, 0] - x * proj[2, 0]) * inv_depth, (proj[0, 1] - x * proj[2, 1]) * inv_depth,
                  (proj[0, 2] - x * proj[2, 2]) * inv_depth)   # d(x)/dX
    b0, b1, b2 = ((proj[1, 0] - y * proj[2, 0]) * inv_depth, (proj[1, 1] - y * proj[2, 1]) * inv_depth,
                  (proj[1, 2] - y * proj[2, 2]) * inv_depth)   # d(y)/dX
    return (fx * xd + s * yd + K[0, 2], fy * yd + K[1, 2],
            p00 * a0 + p01 * b0, p00 * a1 + p01 * b1, p00 * a2 + p01 * b2,
            p10 * a0 + p11 * b0, p10 * a1 + p11 * b1, p10 * a2 + p11 * b2, c2)
