"""Pinhole camera with OpenCV lens distortion, and a rig of cameras: the geometry both sides agree on.

Conventions: world frame in metres; extrinsics map world to camera, ``x_cam = R @ x_world + t``; pixels in the
OpenCV convention (pixel centres at integer coordinates: the image covers [-0.5, w - 0.5) x [-0.5, h - 0.5));
distortion coefficients in OpenCV order (k1, k2, p1, p2, k3). "Normalised" coordinates are the undistorted
x/z, y/z in the camera frame.

Projection and undistortion are written in numpy rather than calling cv2 because ``edgepose.proto`` depends on
numpy only, and they are vectorised over any leading shape. ``project`` matches ``cv2.projectPoints`` (tested
to 1e-6 px); ``undistort_points`` inverts the distortion by Newton's method to 1e-12, where
``cv2.undistortPoints`` stops after 5 fixed-point iterations (visibly off for strong distortion).
"""
from typing import List, Sequence, Tuple

import numpy as np


class CameraError(ValueError):
    """A camera parameter is malformed; the message names the camera, the parameter and the fix."""


def _array(name: str, key: str, value, shape: Tuple[int, ...]) -> np.ndarray:
    try:
        out = np.array(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise CameraError(f"camera {name!r}: {key} must be numbers of shape {shape}, got {value!r}") from None
    if out.shape != shape:
        raise CameraError(f"camera {name!r}: {key} must have shape {shape}, got shape {out.shape}")
    if not np.all(np.isfinite(out)):
        raise CameraError(f"camera {name!r}: {key} must be finite, got {out.tolist()}")
    return out


def rodrigues_to_matrix(rvec) -> np.ndarray:
    """Rotation matrix of a Rodrigues (axis * angle) vector, as ``cv2.Rodrigues``."""
    rvec = np.asarray(rvec, dtype=np.float64).reshape(3)
    angle = np.linalg.norm(rvec)
    if angle < 1e-12:
        return np.eye(3)
    k = rvec / angle
    kx = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + np.sin(angle) * kx + (1.0 - np.cos(angle)) * kx.dot(kx)


def matrix_to_rodrigues(R) -> np.ndarray:
    """Rodrigues vector of a rotation matrix, as ``cv2.Rodrigues`` (angle in [0, pi])."""
    R = np.asarray(R, dtype=np.float64)
    cos = np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0)
    angle = np.arccos(cos)
    if angle < 1e-12:
        return np.zeros(3)
    if np.pi - angle < 1e-6:
        # Near pi the antisymmetric part vanishes: take the axis from the symmetric part R = 2kk^T - I.
        k = np.sqrt(np.clip((np.diag(R) + 1.0) / 2.0, 0.0, None))
        i = int(np.argmax(k))
        k = (R[i] + R[:, i]) / (4.0 * k[i])
        k[i] = np.sqrt(np.clip((R[i, i] + 1.0) / 2.0, 0.0, None))
        return k / np.linalg.norm(k) * angle
    axis = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]]) / (2.0 * np.sin(angle))
    return axis * angle


def skew(v: np.ndarray) -> np.ndarray:
    """Cross-product matrices [v]x of vectors (..., 3) -> (..., 3, 3)."""
    v = np.asarray(v, dtype=np.float64)
    out = np.zeros(v.shape[:-1] + (3, 3))
    out[..., 0, 1], out[..., 0, 2] = -v[..., 2], v[..., 1]
    out[..., 1, 0], out[..., 1, 2] = v[..., 2], -v[..., 0]
    out[..., 2, 0], out[..., 2, 1] = -v[..., 1], v[..., 0]
    return out


def _distortion(x: np.ndarray, y: np.ndarray, dist: np.ndarray, jacobian: bool = False) -> tuple:
    """Distorted (xd, yd) of undistorted normalised x, y (OpenCV model), and with `jacobian` also the
    symmetric Jacobian entries (dxd/dx, dxd/dy = dyd/dx, dyd/dy)."""
    k1, k2, p1, p2, k3 = (dist[..., i] for i in range(5))
    xx, yy, xy = x * x, y * y, x * y
    r2 = xx + yy
    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xd = x * radial + 2.0 * p1 * xy + p2 * (r2 + 2.0 * xx)
    yd = y * radial + p1 * (r2 + 2.0 * yy) + 2.0 * p2 * xy
    if not jacobian:
        return xd, yd
    dradial = 2.0 * (k1 + r2 * (2.0 * k2 + 3.0 * k3 * r2))  # d radial / d r2, times 2
    return (xd, yd, radial + xx * dradial + 2.0 * p1 * y + 6.0 * p2 * x, xy * dradial + 2.0 * p1 * x + 2.0 * p2 * y,
            radial + yy * dradial + 6.0 * p1 * y + 2.0 * p2 * x)


def distort(xn, dist) -> np.ndarray:
    """Undistorted normalised coordinates (..., 2) -> distorted ones, OpenCV model.

    `dist` (..., 5) is k1, k2, p1, p2, k3, broadcast against xn[..., 0] (e.g. (C, 5) with xn (..., C, 2))."""
    xn = np.asarray(xn, dtype=np.float64)
    return np.stack(_distortion(xn[..., 0], xn[..., 1], np.asarray(dist, dtype=np.float64)), axis=-1)


def pixel_jacobian(xn, K, dist) -> np.ndarray:
    """Jacobians (..., 2, 2) of distorted pixels with respect to undistorted normalised coordinates xn (..., 2).

    Their inverses carry pixel covariances into normalised coordinates (``J^-1 S J^-T``)."""
    xn = np.asarray(xn, dtype=np.float64)
    K = np.asarray(K, dtype=np.float64)
    _, _, jxx, jxy, jyy = _distortion(xn[..., 0], xn[..., 1], np.asarray(dist, dtype=np.float64), jacobian=True)
    fx, s, fy = K[..., 0, 0], K[..., 0, 1], K[..., 1, 1]
    return np.stack([np.stack([fx * jxx + s * jxy, fx * jxy + s * jyy], axis=-1),
                     np.stack([fy * jxy, fy * jyy], axis=-1)], axis=-2)


def normalised_to_pixels(xn, K, dist) -> np.ndarray:
    """Undistorted normalised coordinates (..., 2) -> pixels; K (..., 3, 3), dist (..., 5) broadcast."""
    xd = distort(xn, dist)
    K = np.asarray(K, dtype=np.float64)
    return np.stack([K[..., 0, 0] * xd[..., 0] + K[..., 0, 1] * xd[..., 1] + K[..., 0, 2],
                     K[..., 1, 1] * xd[..., 1] + K[..., 1, 2]], axis=-1)


def undistort_points(px, K, dist, iterations: int = 20, tolerance: float = 1e-12) -> np.ndarray:
    """Distorted pixels (..., 2) -> undistorted normalised coordinates (..., 2); K, dist broadcast as above.

    Newton's method on ``distort(x) = xd`` with the analytic 2x2 Jacobian, from ``x = xd``; stops when every
    residual is below `tolerance` (normalised units) or after `iterations` steps."""
    px = np.asarray(px, dtype=np.float64)
    K = np.asarray(K, dtype=np.float64)
    dist = np.asarray(dist, dtype=np.float64)
    ty = (px[..., 1] - K[..., 1, 2]) / K[..., 1, 1]
    tx = (px[..., 0] - K[..., 0, 2] - K[..., 0, 1] * ty) / K[..., 0, 0]
    x, y = tx, ty
    if not np.any(dist):
        return np.stack([x, y], axis=-1)
    for _ in range(iterations):
        xd, yd, jxx, jxy, jyy = _distortion(x, y, dist, jacobian=True)
        rx, ry = xd - tx, yd - ty
        if not ((np.abs(rx) > tolerance) | (np.abs(ry) > tolerance)).any():
            break
        det = jxx * jyy - jxy * jxy
        det = np.where(np.abs(det) < 1e-12, 1e-12, det)
        x, y = x - (jyy * rx - jxy * ry) / det, y - (jxx * ry - jxy * rx) / det
    return np.stack([x, y], axis=-1)


class Camera:
    """One calibrated camera: intrinsics K, distortion (k1, k2, p1, p2, k3), extrinsics world->camera R, t."""

    def __init__(self, name: str, size: Sequence[int], K, dist=None, R=None, t=None):
        if not isinstance(name, str) or not name:
            raise CameraError(f"camera name must be a non-empty string, got {name!r}")
        self.name = name
        try:
            w, h = (int(s) for s in size)
            ok = w > 0 and h > 0 and all(float(s) == int(s) for s in size)
        except (TypeError, ValueError):
            ok = False
        if not ok:
            raise CameraError(f"camera {name!r}: size must be positive integers (width, height), "
                              f"got {size!r}")
        self.size = (w, h)
        self.K = _array(name, "K", K, (3, 3))
        if self.K[0, 0] <= 0 or self.K[1, 1] <= 0:
            raise CameraError(f"camera {name!r}: K focal lengths fx, fy must be positive, "
                              f"got {self.K[0, 0]:g}, {self.K[1, 1]:g}")
        if not np.allclose(self.K[1:, 0], 0.0) or self.K[2, 1] != 0.0 or self.K[2, 2] != 1.0:
            raise CameraError(f"camera {name!r}: K must be upper triangular with K[2, 2] = 1, "
                              f"got {self.K.tolist()}")
        self.dist = np.zeros(5) if dist is None else _array(name, "dist (k1, k2, p1, p2, k3)", dist, (5,))
        self.R = np.eye(3) if R is None else _array(name, "R", R, (3, 3))
        if not np.allclose(self.R.dot(self.R.T), np.eye(3), atol=1e-6) or np.linalg.det(self.R) < 0:
            raise CameraError(f"camera {name!r}: R must be a rotation (orthonormal, det +1), "
                              f"got {self.R.tolist()}")
        self.t = np.zeros(3) if t is None else _array(name, "t", t, (3,))

    def __repr__(self) -> str:
        fx, fy = self.K[0, 0], self.K[1, 1]
        centre = self.center.round(3).tolist()
        return f"Camera({self.name!r}, size={self.size}, f=({fx:.1f}, {fy:.1f}), centre={centre})"

    @property
    def projection_matrix(self) -> np.ndarray:
        """K [R | t], (3, 4): homogeneous world point -> homogeneous undistorted pixel."""
        return self.K.dot(np.hstack([self.R, self.t[:, None]]))

    @property
    def center(self) -> np.ndarray:
        """Optical centre in world coordinates, -R^T t."""
        return -self.R.T.dot(self.t)

    def world_to_camera(self, points) -> np.ndarray:
        """World points (..., 3) -> camera-frame points (..., 3)."""
        return np.asarray(points, dtype=np.float64).dot(self.R.T) + self.t

    def in_front(self, points) -> np.ndarray:
        """Mask (...,) of world points (..., 3) with positive depth in this camera."""
        return self.world_to_camera(points)[..., 2] > 0

    def in_image(self, px) -> np.ndarray:
        """Mask (...,) of pixels (..., 2) inside the image, [-0.5, w - 0.5) x [-0.5, h - 0.5)."""
        px = np.asarray(px, dtype=np.float64)
        w, h = self.size
        return (px[..., 0] >= -0.5) & (px[..., 0] < w - 0.5) & (px[..., 1] >= -0.5) & (px[..., 1] < h - 0.5)

    def project(self, points) -> np.ndarray:
        """World points (..., 3) -> distorted pixels (..., 2), as ``cv2.projectPoints``.

        Points behind the camera project like in OpenCV (through the division by depth): mask them with
        ``in_front``."""
        cam = self.world_to_camera(points)
        return self.normalised_to_pixels(cam[..., :2] / cam[..., 2:3])

    def distort(self, xn) -> np.ndarray:
        """Undistorted normalised coordinates (..., 2) -> distorted normalised coordinates (..., 2)."""
        return distort(xn, self.dist)

    def normalised_to_pixels(self, xn) -> np.ndarray:
        """Undistorted normalised coordinates (..., 2) -> distorted pixels (..., 2)."""
        return normalised_to_pixels(xn, self.K, self.dist)

    def undistort_points(self, px, iterations: int = 20, tolerance: float = 1e-12) -> np.ndarray:
        """Distorted pixels (..., 2) -> undistorted normalised coordinates (..., 2) (``undistort_points``)."""
        return undistort_points(px, self.K, self.dist, iterations=iterations, tolerance=tolerance)


class CameraRig:
    """An ordered, fixed set of cameras with the stacked and pairwise geometry the backend needs.

    Attributes K (C, 3, 3), dist (C, 5), R (C, 3, 3), t (C, 3) and sizes (C, 2) are the cameras' parameters
    stacked once; methods take points with the camera axis second to last, (..., C, 2)."""

    def __init__(self, cameras: Sequence[Camera]):
        cameras = list(cameras)
        if not cameras:
            raise CameraError("a camera rig needs at least one camera, got none")
        names = [c.name for c in cameras]
        if len(set(names)) != len(names):
            raise CameraError(f"camera names must be unique, got {names!r}")
        self.cameras: List[Camera] = cameras
        self.names = names
        self._positions = {name: i for i, name in enumerate(names)}   # index() once per frame of every set
        self.K = np.stack([c.K for c in cameras])
        self.dist = np.stack([c.dist for c in cameras])
        self.R = np.stack([c.R for c in cameras])
        self.t = np.stack([c.t for c in cameras])
        self.sizes = np.array([c.size for c in cameras], dtype=np.float64)

    def __len__(self) -> int:
        return len(self.cameras)

    def __getitem__(self, index: int) -> Camera:
        return self.cameras[index]

    def __iter__(self):
        return iter(self.cameras)

    def index(self, name: str) -> int:
        """Position of the camera called `name`."""
        try:
            return self._positions[name]
        except KeyError:
            raise CameraError(f"no camera named {name!r} in the rig; cameras are {self.names!r}") from None

    @property
    def projection_matrices(self) -> np.ndarray:
        """(C, 3, 4) stack of K [R | t]."""
        return np.einsum("cab,cbd->cad", self.K, self.normalised_projection_matrices)

    @property
    def normalised_projection_matrices(self) -> np.ndarray:
        """(C, 3, 4) stack of [R | t]: world point -> homogeneous normalised coordinates."""
        return np.concatenate([self.R, self.t[:, :, None]], axis=2)

    def essential_matrices(self) -> np.ndarray:
        """(C, C, 3, 3) E[i, j] with ``x_j^T E[i, j] x_i = 0`` for normalised homogeneous points x_i, x_j.

        E[i, i] is zero. The epipolar line of x_i in view j is ``E[i, j] @ x_i``."""
        R_ij = np.einsum("jab,icb->ijac", self.R, self.R)  # R_j R_i^T
        t_ij = self.t[None, :, :] - np.einsum("ijab,ib->ija", R_ij, self.t)  # t_j - R_ij t_i
        return np.einsum("ijab,ijbc->ijac", skew(t_ij), R_ij)

    def fundamental_matrices(self) -> np.ndarray:
        """(C, C, 3, 3) F[i, j] with ``u_j^T F[i, j] u_i = 0`` for undistorted homogeneous pixels."""
        Kinv = np.linalg.inv(self.K)
        return np.einsum("jba,ijbc,icd->ijad", Kinv, self.essential_matrices(), Kinv)

    def world_to_camera(self, points) -> np.ndarray:
        """World points (..., 3) -> camera-frame points (..., C, 3) in every camera."""
        return np.einsum("cab,...b->...ca", self.R, np.asarray(points, dtype=np.float64)) + self.t

    def project(self, points) -> np.ndarray:
        """World points (..., 3) -> distorted pixels (..., C, 2) in every camera."""
        cam = self.world_to_camera(points)
        return normalised_to_pixels(cam[..., :2] / cam[..., 2:3], self.K, self.dist)

    def undistort_points(self, px) -> np.ndarray:
        """Distorted pixels (..., C, 2), one per camera -> undistorted normalised coordinates (..., C, 2)."""
        return undistort_points(px, self.K, self.dist)

    def in_image(self, px) -> np.ndarray:
        """Mask (..., C) of pixels (..., C, 2) inside each camera's image."""
        px = np.asarray(px, dtype=np.float64)
        return np.all((px >= -0.5) & (px < self.sizes - 0.5), axis=-1)
