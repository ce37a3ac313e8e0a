"""Multi-view triangulation of 2D joints with their uncertainty (paper Sec. III-B), per joint in compiled loops.

Input layout: persons x joints x cameras, (P, J, C, ...). Per joint:
1. lens distortion is removed first, so the DLT runs on normalised coordinates with the [R | t] matrices;
2. weighted DLT (paper eq. 4): each row of A is scaled by the view's confidence over the row's L2 norm;
   solved in closed form from the 4x4 normal matrix (see ``_solve``);
3. outlier views: while the worst used view reprojects more than `outlier_px` from its detection and more
   than two views remain, that view is dropped and the joint triangulated again; a joint whose last two
   views still disagree by more than `outlier_px` is rejected;
4. the 3D mean and covariance come from the plain unscented transform of the stacked 2D detections with
   their block-diagonal covariance (n = 2 x views used, weights kappa / (n + kappa) and 1 / (2 (n + kappa))):
   each sigma point moves one coordinate direction of one view, so its normal matrix is the mean's with that
   view's share replaced, O(1) per sigma point. They are drawn in normalised coordinates, the 2D covariances
   carried there by the Jacobian of distortion and intrinsics, which spares undistorting every sigma point
   (it agrees with Monte Carlo as closely as undistorting each sigma point does).

Why compiled loops (``jit.kernel``): a few cameras x 17 joints are too few for numpy's per-call cost, which
made up most of the former batched formulation (checked against it when replaced: points within 1e-11 m,
covariances within 1e-11 relative, the same views used, on 200 random scenes; the same arithmetic in
another order). ``edgepose bench backend --json``, triangulation median
(including ``association.gather``), lowest of 3 runs (64 / 12: 2), the former and this alternating, load
0.9-1.7: 4 cameras / 1 person 1.60 -> 0.12 ms, 16 / 6 5.6 -> 0.89 ms, 64 / 12 28 -> 6.4 ms.
"""
import math
from typing import NamedTuple

import numpy as np
from edgepose.proto.camera import CameraRig

from .camera_kernels import camera_point, inverse_pixel_jacobian, reprojection_error, undistort
from .jit import kernel
from .rig_constants import rig_constants


class Triangulated(NamedTuple):
    points: np.ndarray      # (P, J, 3) metres; NaN where not valid
    cov: np.ndarray         # (P, J, 6) m^2, xx, xy, xz, yy, yz, zz; NaN where not valid
    conf: np.ndarray        # (P, J) mean confidence of the views used; 0 where not valid
    used: np.ndarray        # (P, J, C) bool, the views that went into each joint
    num_views: np.ndarray   # (P, J) int, number of views used (0 where not valid)
    valid: np.ndarray       # (P, J) bool


@kernel
def _add_row(M, proj, k: int, u: float, weight: float, sign: float) -> None:
    """Add sign x the share of one DLT row to the normal matrix A^T A in M (9,): the row r = u p3 - pk
    (u = x for k = 0, y for k = 1; pk, p3 rows of proj (3, 4)) scaled by weight / |r|. M holds the entries
    the solve reads: a00 a01 a02 a11 a12 a22 of the 3x3 block, then a03 a13 a23 of the last column."""
    r0 = u * proj[2, 0] - proj[k, 0]
    r1 = u * proj[2, 1] - proj[k, 1]
    r2 = u * proj[2, 2] - proj[k, 2]
    r3 = u * proj[2, 3] - proj[k, 3]
    norm2 = r0 * r0 + r1 * r1 + r2 * r2 + r3 * r3
    s = sign * weight * weight / (norm2 if norm2 > 0 else 1.0)
    M[0] += s * r0 * r0
    M[1] += s * r0 * r1
    M[2] += s * r0 * r2
    M[3] += s * r1 * r1
    M[4] += s * r1 * r2
    M[5] += s * r2 * r2
    M[6] += s * r0 * r3
    M[7] += s * r1 * r3
    M[8] += s * r2 * r3


@kernel
def _add_view(M, proj, x: float, y: float, weight: float, sign: float) -> None:
    """Add sign x one view's share (its x and y rows, ``_add_row``) of the DLT normal matrix to M."""
    _add_row(M, proj, 0, x, weight, sign)
    _add_row(M, proj, 1, y, weight, sign)


@kernel
def _solve(M, out) -> None:
    """The point out (3,) minimising |A [x, 1]|^2 for the normal matrix M (9,) (see ``_add_view``); NaN if
    degenerate.

    This is the inhomogeneous DLT (Hartley & Zisserman 12.2): for points at finite distance it matches the
    SVD solution, here in closed form (adjugate of the 3x3 block); an eigen-decomposition of the 4x4 matrix
    costs far more."""
    a00, a01, a02, a11, a12, a22 = M[0], M[1], M[2], M[3], M[4], M[5]
    b0, b1, b2 = -M[6], -M[7], -M[8]
    c00, c01, c02 = a11 * a22 - a12 * a12, a02 * a12 - a01 * a22, a01 * a12 - a02 * a11
    c11, c12, c22 = a00 * a22 - a02 * a02, a01 * a02 - a00 * a12, a00 * a11 - a01 * a01
    det = a00 * c00 + a01 * c01 + a02 * c02
    scale = abs(a00 * a11 * a22)
    if abs(det) > 1e-12 * (scale if scale > 0 else 1.0):
        inv_det = 1.0 / det
    else:
        inv_det = np.nan
    out[0] = (c00 * b0 + c01 * b1 + c02 * b2) * inv_det
    out[1] = (c01 * b0 + c11 * b1 + c12 * b2) * inv_det
    out[2] = (c02 * b0 + c12 * b1 + c22 * b2) * inv_det


@kernel
def _weighted_dlt(proj, xn, weights):
    """Points (N, 3) of the weighted DLT of normalised points xn (N, C, 2) with weights (N, C)."""
    N, C = weights.shape
    out = np.empty((N, 3))
    M = np.empty(9)
    for i in range(N):
        M.fill(0.0)
        for c in range(C):
            if weights[i, c] != 0.0:
                _add_view(M, proj[c], xn[i, c, 0], xn[i, c, 1], weights[i, c], 1.0)
        _solve(M, out[i])
    return out


def weighted_dlt(proj: np.ndarray, xn: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """Points (..., 3) from normalised 2D points xn (..., C, 2) with per-view weights (..., C) >= 0.

    `proj` (C, 3, 4) maps world points to homogeneous normalised coordinates. Views of weight 0 are ignored;
    a point with fewer than two weighted views is NaN or meaningless (the caller masks it)."""
    proj, xn, weights = (np.asarray(a, dtype=np.float64) for a in (proj, xn, weights))
    C = proj.shape[0]
    if xn.shape[-2:] != (C, 2) or proj.shape != (C, 3, 4) or weights.shape[-1:] != (C,):
        raise ValueError(f"weighted_dlt: expected proj (C, 3, 4), xn (..., C, 2) and weights (..., C), "
                         f"got {proj.shape}, {xn.shape} and {weights.shape}")
    lead = np.broadcast_shapes(xn.shape[:-2], weights.shape[:-1])
    out = _weighted_dlt(np.require(proj, requirements="CW"),
                        np.require(np.broadcast_to(xn, lead + (C, 2)).reshape(-1, C, 2), requirements="CW"),
                        np.require(np.broadcast_to(weights, lead + (C,)).reshape(-1, C), requirements="CW"))
    return out.reshape(lead + (3,))


@kernel
def _copy(out, values) -> None:
    """out[:] = values, as a loop (numba compiles an array-to-array slice assignment for seconds)."""
    for i in range(len(values)):
        out[i] = values[i]


@kernel
def _add_outer(out, weight: float, point, mean) -> None:
    """Add weight (point - mean)(point - mean)^T to the packed covariance out (6,) (xx, xy, xz, yy, yz, zz)."""
    i = 0
    for a in range(3):
        for b in range(a, 3):
            out[i] += weight * (point[a] - mean[a]) * (point[b] - mean[b])
            i += 1


@kernel
def _triangulate(joints, conf, cov, proj, K, dist, min_conf: float, outlier_px: float, kappa: float,
                 min_views: int):
    """``triangulate`` over (P, J, C) arrays: points, packed covariances, mean confidence, used views, number
    of views, valid; one joint at a time, every step a loop over its cameras."""
    P, J, C = conf.shape
    points = np.full((P, J, 3), np.nan)
    cov3 = np.full((P, J, 6), np.nan)
    mean_conf = np.zeros((P, J))
    used = np.zeros((P, J, C), dtype=np.bool_)
    num_views = np.zeros((P, J), dtype=np.int64)
    valid = np.zeros((P, J), dtype=np.bool_)
    xn = np.empty((C, 2))
    M = np.empty(9)
    Ms, without, with_x = np.empty(9), np.empty(9), np.empty(9)
    X = np.empty(3)
    sigma = np.empty((4 * C, 3))    # the sigma points' DLT solutions, (direction k, view c) at k * C + c
    for p in range(P):
        for j in range(J):
            use = used[p, j]
            n = 0
            for c in range(C):
                ok = conf[p, j, c] > min_conf
                for e in range(2):
                    ok = ok and math.isfinite(joints[p, j, c, e])
                for e in range(3):
                    ok = ok and math.isfinite(cov[p, j, c, e])
                use[c] = ok
                if ok:
                    xn[c, 0], xn[c, 1] = undistort(joints[p, j, c, 0], joints[p, j, c, 1], K[c], dist[c])
                    n += 1
            error = -np.inf
            for _ in range(C):  # each pass drops at most one view; a pass that drops none ends the loop
                M.fill(0.0)
                for c in range(C):
                    if use[c]:
                        _add_view(M, proj[c], xn[c, 0], xn[c, 1], conf[p, j, c], 1.0)
                _solve(M, X)
                worst, error, nan_error = 0, -np.inf, False
                for c in range(C):
                    if use[c]:
                        e = reprojection_error(X[0], X[1], X[2], proj[c], K[c], dist[c], joints[p, j, c, 0],
                                               joints[p, j, c, 1])
                        if math.isnan(e):
                            nan_error = True
                        elif e > error:
                            worst, error = c, e
                if nan_error:
                    error = np.nan
                if not (error > outlier_px and n > 2):
                    break
                use[worst] = False
                n -= 1
            in_front = True
            for c in range(C):
                if use[c]:
                    in_front = in_front and camera_point(X[0], X[1], X[2], proj[c])[2] > 0
            if not (n >= min_views and error <= outlier_px and in_front):
                use.fill(False)
                continue
            valid[p, j] = True
            num_views[p, j] = n
            total = 0.0
            for c in range(C):
                if use[c]:
                    total += conf[p, j, c]
            mean_conf[p, j] = total / n
            # Unscented transform: sigma points +-sqrt(lam) (columns of each view's 2D Cholesky factor), each
            # the mean's normal matrix with that view's share replaced.
            lam = 2.0 * n + kappa
            root = math.sqrt(lam)
            for c in range(C):
                if not use[c]:
                    continue
                a, b, cc, d = inverse_pixel_jacobian(xn[c, 0], xn[c, 1], K[c], dist[c])
                sxx, sxy, syy = cov[p, j, c, 0], cov[p, j, c, 1], cov[p, j, c, 2]
                nxx = a * a * sxx + 2.0 * a * b * sxy + b * b * syy  # A S A^T, A = J^-1 = [[a, b], [cc, d]]
                nxy = a * cc * sxx + (a * d + b * cc) * sxy + b * d * syy
                nyy = cc * cc * sxx + 2.0 * cc * d * sxy + d * d * syy
                l11 = math.sqrt(max(nxx, 0.0))  # lower Cholesky factor, PSD-clipped
                l21 = nxy / l11 if l11 > 0 else 0.0
                l22 = math.sqrt(max(nyy - l21 * l21, 0.0))
                x, y, w = xn[c, 0], xn[c, 1], conf[p, j, c]
                _copy(without, M)
                _add_view(without, proj[c], x, y, w, -1.0)
                _copy(with_x, without)  # the columns (0, l22) leave the x row as it is
                _add_row(with_x, proj[c], 0, x, w, 1.0)
                for k in range(4):
                    sign = 1.0 if k < 2 else -1.0
                    if k % 2 == 0:  # +-(l11, l21)
                        _copy(Ms, without)
                        _add_view(Ms, proj[c], x + sign * root * l11, y + sign * root * l21, w, 1.0)
                    else:  # +-(0, l22)
                        _copy(Ms, with_x)
                        _add_row(Ms, proj[c], 1, y + sign * root * l22, w, 1.0)
                    _solve(Ms, sigma[k * C + c])
            w0, ws = kappa / lam, 1.0 / (2.0 * lam)
            mean = points[p, j]
            for e in range(3):
                mean[e] = w0 * X[e]
            for k in range(4):
                for c in range(C):
                    if use[c]:
                        for e in range(3):
                            mean[e] += ws * sigma[k * C + c, e]
            out = cov3[p, j]
            out[:] = 0.0
            _add_outer(out, w0, X, mean)
            for k in range(4):
                for c in range(C):
                    if use[c]:
                        _add_outer(out, ws, sigma[k * C + c], mean)
    return points, cov3, mean_conf, used, num_views, valid


def triangulate(rig: CameraRig, joints: np.ndarray, conf: np.ndarray, cov: np.ndarray, min_conf: float = 0.3,
                outlier_px: float = 30.0, ut_kappa: float = 0.5, min_views: int = 2) -> Triangulated:
    """Triangulate P persons' J joints seen by the rig's C cameras.

    joints (P, J, C, 2) distorted pixels, conf (P, J, C) in [0, 1], cov (P, J, C, 3) xx, xy, yy in px^2.
    A view counts where conf > `min_conf` and its values are finite. `outlier_px` is the reprojection error
    beyond which the worst view is dropped, `ut_kappa` the UT's kappa, `min_views` (>= 2) the fewest views
    a joint needs."""
    joints, conf, cov = (np.ascontiguousarray(a, dtype=np.float64) for a in (joints, conf, cov))
    P, J, C = conf.shape
    if joints.shape != (P, J, C, 2) or cov.shape != (P, J, C, 3) or C != len(rig):
        raise ValueError(f"triangulate: expected joints (P, J, {len(rig)}, 2), conf (P, J, {len(rig)}) and "
                         f"cov (P, J, {len(rig)}, 3), got {joints.shape}, {conf.shape}, {cov.shape}")
    if min_views < 2:
        raise ValueError(f"triangulate: min_views must be >= 2, got {min_views}")
    out = _triangulate(joints, conf, cov, rig_constants(rig).projection, rig.K, rig.dist, float(min_conf),
                       float(outlier_px), float(ut_kappa), int(min_views))
    return Triangulated(*out)
