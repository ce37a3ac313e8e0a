"""Multi-view triangulation of 2D joints with their uncertainty (paper Sec. III-B), batched over all joints.

Input layout: persons x joints x cameras, (P, J, C, ...). Per joint:
1. lens distortion is removed first, so the DLT runs on normalised coordinates with the [R | t] matrices;
2. weighted DLT (paper eq. 4): each row of A is scaled by the view's confidence over the row's L2 norm;
   solved in closed form from the 4x4 normal matrix (see ``solve_normals``);
3. outlier views: while the worst used view reprojects more than `outlier_px` from its detection and more
   than two views remain, that view is dropped and the joint triangulated again; a joint whose last two
   views still disagree by more than `outlier_px` is rejected;
4. the 3D mean and covariance come from the plain unscented transform of the stacked 2D detections with
   their block-diagonal covariance (n = 2 x views used, weights kappa / (n + kappa) and 1 / (2 (n + kappa))):
   the sigma points are one more batch dimension of the same DLT. They are drawn in normalised coordinates,
   the 2D covariances carried there by the Jacobian of distortion and intrinsics, which spares undistorting
   every sigma point (it agrees with Monte Carlo as closely as undistorting each sigma point does).
"""
from typing import NamedTuple

import numpy as np
from edgepose.proto.camera import CameraRig, pixel_jacobian

from .covariances import pack, unpack


class Triangulated(NamedTuple):
    points: np.ndarray      # (P, J, 3) metres; NaN where not valid
    cov: np.ndarray         # (P, J, 6) m^2, xx, xy, xz, yy, yz, zz; NaN where not valid
    conf: np.ndarray        # (P, J) mean confidence of the views used; 0 where not valid
    used: np.ndarray        # (P, J, C) bool, the views that went into each joint
    num_views: np.ndarray   # (P, J) int, number of views used (0 where not valid)
    valid: np.ndarray       # (P, J) bool


# The entries of a symmetric 4x4 normal matrix that the solve reads (row-major indices): the 3x3 block's upper
# triangle a00 a01 a02 a11 a12 a22, then the last column's m03 m13 m23.
_USED = np.array([0, 1, 2, 5, 6, 10, 3, 7, 11])


def view_normals(proj: np.ndarray, xn: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """Each view's share (..., C, 9) of the DLT normal matrix A^T A (its `_USED` entries), rows scaled by
    weight / row norm.

    xn (..., C, 2) normalised points, weights (..., C) >= 0, proj (C, 3, 4) the [R | t] matrices. A row is
    r = u p3 - pk (u = x or y, pk its row of proj), so r r^T = u^2 p3 p3^T - u (p3 pk^T + pk p3^T) + pk pk^T:
    per view a fixed set of six 4x4 matrices, combined with per-point coefficients by one batched matrix
    product per camera (much faster than forming the outer products point by point)."""
    p3, pk = proj[:, 2], proj[:, :2]  # (C, 4), (C, 2, 4)
    p3p3 = p3[:, :, None] * p3[:, None, :]
    cross = p3[:, None, :, None] * pk[:, :, None, :]
    basis = np.stack([np.broadcast_to(p3p3[:, None], cross.shape), -(cross + np.swapaxes(cross, -1, -2)),
                      pk[:, :, :, None] * pk[:, :, None, :]], axis=2).reshape(len(proj), 6, 16)[..., _USED]
    norm2 = xn * xn * np.sum(p3 * p3, -1)[:, None] - 2.0 * xn * np.sum(pk * p3[:, None], -1) + np.sum(pk * pk, -1)
    w2 = weights[..., None] ** 2 / np.where(norm2 > 0, norm2, 1.0)  # (..., C, 2)
    coef = np.stack([w2 * xn * xn, w2 * xn, w2], axis=-1).reshape(xn.shape[:-1] + (6,))  # (..., C, 6)
    lead = xn.shape[:-2]
    flat = np.moveaxis(coef.reshape((-1,) + coef.shape[-2:]), 1, 0)  # (C, B, 6)
    out = np.moveaxis(np.matmul(flat, basis), 0, 1)  # (B, C, 9)
    return out.reshape(lead + (len(proj), len(_USED)))


def solve_normals(M: np.ndarray) -> np.ndarray:
    """Points (..., 3) minimising |A [x, 1]|^2 for normal matrices M = A^T A given by their `_USED` entries
    (..., 9); NaN if degenerate.

    This is the inhomogeneous DLT (Hartley & Zisserman 12.2): for points at finite distance it matches the
    SVD solution and it is solved in closed form (adjugate of the 3x3 block), vectorised; a batched
    eigen-decomposition of the 4x4 matrices costs ~40x more here."""
    a00, a01, a02, a11, a12, a22 = (M[..., i] for i in range(6))
    b0, b1, b2 = -M[..., 6], -M[..., 7], -M[..., 8]
    c00, c01, c02 = a11 * a22 - a12 * a12, a02 * a12 - a01 * a22, a01 * a12 - a02 * a11
    c11, c12, c22 = a00 * a22 - a02 * a02, a01 * a02 - a00 * a12, a00 * a11 - a01 * a01
    det = a00 * c00 + a01 * c01 + a02 * c02
    scale = np.abs(a00 * a11 * a22)
    ok = np.abs(det) > 1e-12 * np.where(scale > 0, scale, 1.0)
    inv_det = np.where(ok, 1.0 / np.where(ok, det, 1.0), np.nan)
    return np.stack([c00 * b0 + c01 * b1 + c02 * b2, c01 * b0 + c11 * b1 + c12 * b2,
                     c02 * b0 + c12 * b1 + c22 * b2], axis=-1) * inv_det[..., None]


def weighted_dlt(proj: np.ndarray, xn: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """Points (..., 3) from normalised 2D points xn (..., C, 2) with per-view weights (..., C) >= 0.

    `proj` (C, 3, 4) maps world points to homogeneous normalised coordinates. Views of weight 0 are ignored;
    a point with fewer than two weighted views is NaN or meaningless (the caller masks it)."""
    return solve_normals(np.sum(view_normals(proj, xn, weights), axis=-2))


def _chol2(cov: np.ndarray) -> np.ndarray:
    """Lower Cholesky factors (..., 2, 2) of symmetric 2x2 matrices (..., 2, 2), PSD-clipped."""
    l11 = np.sqrt(np.maximum(cov[..., 0, 0], 0.0))
    l21 = np.where(l11 > 0, cov[..., 1, 0] / np.where(l11 > 0, l11, 1.0), 0.0)
    l22 = np.sqrt(np.maximum(cov[..., 1, 1] - l21 * l21, 0.0))
    out = np.zeros(cov.shape)
    out[..., 0, 0], out[..., 1, 0], out[..., 1, 1] = l11, l21, l22
    return out


def normalised_covariances(rig: CameraRig, xn: np.ndarray, cov: np.ndarray) -> np.ndarray:
    """Pixel covariances (..., C, 3) of the detections at normalised points xn (..., C, 2) -> covariances
    (..., C, 2, 2) in normalised coordinates, through the inverse Jacobian of distortion and intrinsics."""
    J = pixel_jacobian(xn, rig.K, rig.dist)
    det = J[..., 0, 0] * J[..., 1, 1] - J[..., 0, 1] * J[..., 1, 0]
    inv = np.stack([np.stack([J[..., 1, 1], -J[..., 0, 1]], axis=-1),
                    np.stack([-J[..., 1, 0], J[..., 0, 0]], axis=-1)], axis=-2) / det[..., None, None]
    return np.matmul(np.matmul(inv, unpack(cov)), np.swapaxes(inv, -1, -2))


def unscented_triangulation(rig: CameraRig, xn: np.ndarray, cov: np.ndarray, weights: np.ndarray,
                            used: np.ndarray, kappa: float = 0.5):
    """UT mean (N, 3) and covariance (N, 3, 3) of the weighted DLT of N joints.

    xn (N, C, 2) undistorted normalised detections, cov (N, C, 2, 2) their covariances in the same units,
    weights (N, C) DLT weights, used (N, C) the views that count (weights are 0 elsewhere). Each sigma point
    moves one coordinate direction of one view, so its normal matrix is the mean's with that view's share
    replaced: the cost is O(C) per sigma point, not O(C^2). (Not ``unscented.sigma_points``: n and so the
    weights differ per joint, and the block-diagonal covariance needs no n x n Cholesky.)"""
    N, C = used.shape
    n = 2.0 * used.sum(axis=1)  # (N,) dimension of the stacked 2D measurement
    lam = n + kappa
    # sqrt(lam) L as (N, 4, C, 2): for each view the columns +l0, +l1, -l0, -l1; zero for unused views.
    cols = np.swapaxes(_chol2(cov), -1, -2) * (np.sqrt(lam)[:, None, None, None] * used[:, :, None, None])
    cols = np.concatenate([cols, -cols], axis=2).transpose(0, 2, 1, 3)
    proj = rig.normalised_projection_matrices
    Q0 = view_normals(proj, xn, weights)  # (N, C, 9)
    Qs = view_normals(proj, xn[:, None] + cols, weights[:, None])  # (N, 4, C, 9)
    M0 = Q0.sum(axis=1)
    Ms = (M0[:, None, None] - Q0[:, None] + Qs).reshape(N, 4 * C, len(_USED))
    points = solve_normals(np.concatenate([M0[:, None], Ms], axis=1))  # (N, 1 + 4C, 3)
    w_sigma = np.broadcast_to(used[:, None, :], (N, 4, C)).reshape(N, 4 * C) / (2.0 * lam[:, None])
    w = np.concatenate([(kappa / lam)[:, None], w_sigma], axis=1)  # (N, 1 + 4C), sums to 1
    mean = np.einsum("ns,nsa->na", w, points)
    dev = points - mean[:, None]
    return mean, np.einsum("ns,nsa,nsb->nab", w, dev, dev)


def triangulate(rig: CameraRig, joints: np.ndarray, conf: np.ndarray, cov: np.ndarray, min_conf: float = 0.3,
                outlier_px: float = 30.0, ut_kappa: float = 0.5, min_views: int = 2) -> Triangulated:
    """Triangulate P persons' J joints seen by the rig's C cameras.

    joints (P, J, C, 2) distorted pixels, conf (P, J, C) in [0, 1], cov (P, J, C, 3) xx, xy, yy in px^2.
    A view counts where conf > `min_conf` and its values are finite. `outlier_px` is the reprojection error
    beyond which the worst view is dropped, `ut_kappa` the UT's kappa, `min_views` (>= 2) the fewest views
    a joint needs."""
    joints, conf, cov = (np.asarray(a, dtype=np.float64) for a in (joints, conf, cov))
    P, J, C = conf.shape
    if joints.shape != (P, J, C, 2) or cov.shape != (P, J, C, 3) or C != len(rig):
        raise ValueError(f"triangulate: expected joints (P, J, {len(rig)}, 2), conf (P, J, {len(rig)}) and "
                         f"cov (P, J, {len(rig)}, 3), got {joints.shape}, {conf.shape}, {cov.shape}")
    if min_views < 2:
        raise ValueError(f"triangulate: min_views must be >= 2, got {min_views}")
    used = (conf > min_conf) & np.isfinite(joints).all(-1) & np.isfinite(cov).all(-1)
    joints = np.where(used[..., None], joints, 0.0)
    cov = np.where(used[..., None], cov, 0.0)
    weights = np.where(used, conf, 0.0)
    proj = rig.normalised_projection_matrices
    xn = rig.undistort_points(joints)
    for _ in range(C):  # each pass drops at most one view per joint; a pass that drops none ends the loop
        points = weighted_dlt(proj, xn, np.where(used, weights, 0.0))
        error = np.where(used, np.linalg.norm(rig.project(points) - joints, axis=-1), -np.inf)
        worst = np.argmax(error, axis=-1)
        drop = (np.max(error, axis=-1) > outlier_px) & (used.sum(-1) > 2)
        if not drop.any():
            break
        used = used & ~(drop[..., None] & (np.arange(C) == worst[..., None]))
    num_views = used.sum(-1)
    with np.errstate(invalid="ignore"):
        in_front = np.all(~used | (rig.world_to_camera(points)[..., 2] > 0), axis=-1)
    valid = (num_views >= min_views) & (np.max(error, axis=-1) <= outlier_px) & in_front
    used &= valid[..., None]
    out_points = np.full((P, J, 3), np.nan)
    out_cov = np.full((P, J, 6), np.nan)
    weights = np.where(used, weights, 0.0)
    cov_n = normalised_covariances(rig, xn[valid], cov[valid])
    mean, cov3 = unscented_triangulation(rig, xn[valid], cov_n, weights[valid], used[valid], kappa=ut_kappa)
    out_points[valid] = mean
    out_cov[valid] = pack(cov3)
    mean_conf = np.where(valid, (weights * used).sum(-1) / np.maximum(num_views, 1), 0.0)
    return Triangulated(out_points, out_cov, mean_conf, used, np.where(valid, num_views, 0), valid)
