"""Multi-view triangulation of 2D joints with their uncertainty (paper Sec. III-B, refined), per joint in
compiled loops.

Input layout: persons x joints x cameras, (P, J, C, ...). Per joint:
1. lens distortion is removed first, so the DLT runs on normalised coordinates with the [R | t] matrices;
2. weighted DLT (paper eq. 4): each row of A is scaled by the view's confidence over the row's L2 norm;
   solved in closed form from the 4x4 normal matrix (see ``_solve``);
3. outlier views: while the worst used view reprojects more than `outlier_px` from its detection and more
   than two views remain, that view is dropped and the joint triangulated again; a joint whose last two
   views still disagree by more than `outlier_px` is rejected.
Method `paper` ends with
4. the 3D mean and covariance from the plain unscented transform of the stacked 2D detections with
   their block-diagonal covariance (n = 2 x views used, weights kappa / (n + kappa) and 1 / (2 (n + kappa))):
   each sigma point moves one coordinate direction of one view, so its normal matrix is the mean's with that
   view's share replaced, O(1) per sigma point. They are drawn in normalised coordinates, the 2D covariances
   carried there by the Jacobian of distortion and intrinsics, which spares undistorting every sigma point
   (it agrees with Monte Carlo as closely as undistorting each sigma point does).
Method `mahalanobis` (the default) instead
4. starts from step 3's point with every seen view again, and the views of confidence above
   `weak_min_conf` that were too weak to triangulate from (a view counts from `min_conf` on), and runs
   Gauss-Newton / IRLS to the minimum of sum_c rho(r_c^T S_c^-1 r_c): r_c the pixel residual (projection
   with distortion - detection), S_c the view's 2D covariance plus `sigma_floor_px`^2, rho Huber, Cauchy or
   none at `robust_scale` sigmas. The DLT's algebraic error weighs every view alike, so a far view, whose
   pixels are worth decimetres, pulls as hard as a near one, and it ignores the covariances' shape; this is
   the maximum-likelihood point under Gaussian pixel noise. A step that raises the cost is halved. The weak
   views carry information (their covariances are larger): in a big room a far person is seen at low
   confidence by most cameras, and on the large-room simulation with ground-truth association they take
   the per-frame error from 24.8 to 23.5 mm (seed 1; seed 0 24.5 to 23.8, ``tools/oracle-floor.py``);
   whether a joint exists is still for the confident views to say (two or more above `min_conf`), so a
   weakly seen false person gains no joints;
5. after convergence, while more than two views remain, the view with the largest Mahalanobis distance is
   dropped if that exceeds `gate`, else the one farthest from its detection if beyond `outlier_px`, and the
   joint refined again; a joint whose last two views are still beyond `gate` is rejected, and as in step 3;
6. the covariance is the inverse Gauss-Newton information (sum over the views kept of J_c^T S_c^-1 J_c at
   the point), not sigma points pushed through the refinement: that would be 4 n more refinements per
   joint (64 at 16 views), and for the maximum-likelihood estimator at pixel noise far below the
   image scale the two agree to second order; the tests check it against Monte Carlo (and its NEES).
   The robust weights stay out of it: the views kept are inliers by then.
7. with `residual_scale`, each person's joint covariances are multiplied by the a-posteriori variance factor
   of its views (photogrammetry's sigma_0^2): (nu + sum chi2) / (nu + sum dof) over the person's joints, chi2
   a joint's summed squared Mahalanobis distances at the point and dof = 2 x views - 3, nu =
   `residual_prior_dof` (a prior of factor 1). A detector's constants (``noise_model``) are a population's:
   exact detections at confidence 1 still get its sigma of 1.7 % of the person's size (centimetres), which
   let the bone and motion priors pull exact points by millimetres; a person the detector sees badly gets
   larger covariances. Pooled over the person (17 joints x 2-16 views), the factor is stable frame to frame.

Why compiled loops (``jit.kernel``): a few cameras x 17 joints are too few for numpy's per-call cost, which
made up most of the former batched formulation (checked against it when replaced: points within 1e-11 m,
covariances within 1e-11 relative, the same views used, on 200 random scenes; the same arithmetic in
another order). ``edgepose bench backend --json``, triangulation median (method paper)
(including ``association.gather``), lowest of 3 runs (64 / 12: 2), the former and this alternating, load
0.9-1.7: 4 cameras / 1 person 1.60 -> 0.12 ms, 16 / 6 5.6 -> 0.89 ms, 64 / 12 28 -> 6.4 ms.
"""
import math
from typing import NamedTuple

import numpy as np
from edgepose.proto.camera import CameraRig

from .camera_kernels import camera_point, inverse_pixel_jacobian, project_with_jacobian, reprojection_error, undistort
from .jit import kernel
from .rig_constants import rig_constants


class Triangulated(NamedTuple):
    points: np.ndarray      # (P, J, 3) metres; NaN where not valid
    cov: np.ndarray         # (P, J, 6) m^2, xx, xy, xz, yy, yz, zz; NaN where not valid
    conf: np.ndarray        # (P, J) mean confidence of the views used; 0 where not valid
    used: np.ndarray        # (P, J, C) bool, the views that went into each joint
    num_views: np.ndarray   # (P, J) int, number of views used (0 where not valid)
    valid: np.ndarray       # (P, J) bool


METHODS = ("paper", "mahalanobis")
ROBUST_LOSSES = ("none", "huber", "cauchy")
_PAPER, _MAHALANOBIS = 0, 1
_NO_LOSS, _HUBER, _CAUCHY = 0, 1, 2
_STEP_HALVINGS = 5  # a Gauss-Newton step that raises the cost is halved this often before the iteration ends


class Refinement(NamedTuple):
    """How ``triangulate`` estimates each joint: the config's `triangulation` keys (``proto.config_backend``)."""

    method: str = "mahalanobis"     # METHODS: the weighted DLT + UT alone ("paper"), or refined from it
    robust_loss: str = "huber"      # ROBUST_LOSSES, on each view's Mahalanobis distance
    robust_scale: float = 2.0       # Mahalanobis distance (sigmas) beyond which the loss discounts a view
    gate: float = 5.0               # after convergence the worst view beyond this distance is dropped (>= 2 kept)
    iterations: int = 10            # Gauss-Newton / IRLS steps per joint at most
    tolerance_m: float = 1e-5       # a shorter step ends the iteration
    sigma_floor_px: float = 0.5     # its square is added to every view's 2D variances
    residual_scale: bool = True     # each person's covariances x its a-posteriori variance factor (step 7)
    residual_prior_dof: float = 2.0  # the factor's prior weight, in degrees of freedom at factor 1
    weak_min_conf: float = 0.05     # views above it (and below min_conf) join the refinement of a joint (step 4)

    def checked(self) -> "Refinement":
        """Self, or ValueError naming the bad setting."""
        if self.method not in METHODS or self.robust_loss not in ROBUST_LOSSES:
            raise ValueError(f"triangulate: method must be one of {METHODS} and robust_loss one of "
                             f"{ROBUST_LOSSES}, got {self.method!r} and {self.robust_loss!r}")
        if not (self.robust_scale > 0 and self.gate > 0 and self.iterations >= 1 and self.tolerance_m > 0
                and self.sigma_floor_px > 0 and self.residual_prior_dof > 0 and 0 <= self.weak_min_conf <= 1):
            raise ValueError(f"triangulate: robust_scale, gate, iterations, tolerance_m, sigma_floor_px and "
                             f"residual_prior_dof must be > 0 and weak_min_conf in [0, 1], got {self}")
        return self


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
def _robust(d2: float, loss: int, scale: float) -> tuple:
    """The robust loss rho of a squared Mahalanobis distance d2 and its derivative (the IRLS weight): none
    rho = d2; huber d2 up to scale^2, then 2 scale sqrt(d2) - scale^2; cauchy scale^2 log(1 + d2 / scale^2)."""
    if loss == _HUBER:
        if d2 <= scale * scale:
            return d2, 1.0
        d = math.sqrt(d2)
        return 2.0 * scale * d - scale * scale, scale / d
    if loss == _CAUCHY:
        s2 = scale * scale
        return s2 * math.log1p(d2 / s2), 1.0 / (1.0 + d2 / s2)
    return d2, 1.0


@kernel
def _information(sxx: float, sxy: float, syy: float, floor2: float) -> tuple:
    """Entries (xx, xy, yy) of the inverse of a 2D covariance plus floor2 on the diagonal; the input clipped to
    positive semi-definite first, so the inverse always exists (floor2 > 0)."""
    sxx, syy = max(sxx, 0.0), max(syy, 0.0)
    bound = math.sqrt(sxx * syy)
    sxy = min(max(sxy, -bound), bound)
    sxx, syy = sxx + floor2, syy + floor2
    inv_det = 1.0 / (sxx * syy - sxy * sxy)
    return syy * inv_det, -sxy * inv_det, sxx * inv_det


@kernel
def _normal_equations(X, uv, info, use, proj, K, dist, loss: int, scale: float, H, g, d2) -> float:
    """The robust cost sum_c rho(d2_c) at X over the used views, and its IRLS normal equations at X: H (6,)
    = sum w_c J_c^T W_c J_c packed (xx, xy, xz, yy, yz, zz), g (3,) = sum w_c J_c^T W_c r_c, with r_c the
    pixel residual (projected - detected uv (C, 2)), W_c the view's information info (C, 3), w_c = rho'(d2_c);
    d2 (2, C) gets each used view's squared Mahalanobis (row 0) and pixel (row 1) distance. inf where the
    point is behind a used camera."""
    H.fill(0.0)
    g.fill(0.0)
    cost = 0.0
    for c in range(len(use)):
        if not use[c]:
            continue
        pu, pv, j0, j1, j2, k0, k1, k2, depth = project_with_jacobian(X[0], X[1], X[2], proj[c], K[c], dist[c])
        if not depth > 0:
            return np.inf
        ru, rv = pu - uv[c, 0], pv - uv[c, 1]
        wxx, wxy, wyy = info[c, 0], info[c, 1], info[c, 2]
        q0, q1 = wxx * ru + wxy * rv, wxy * ru + wyy * rv    # W r
        d2[0, c] = ru * q0 + rv * q1
        d2[1, c] = ru * ru + rv * rv
        rho, w = _robust(d2[0, c], loss, scale)
        cost += rho
        a0, a1, a2 = w * (wxx * j0 + wxy * k0), w * (wxx * j1 + wxy * k1), w * (wxx * j2 + wxy * k2)  # w W J
        b0, b1, b2 = w * (wxy * j0 + wyy * k0), w * (wxy * j1 + wyy * k1), w * (wxy * j2 + wyy * k2)
        H[0] += j0 * a0 + k0 * b0
        H[1] += j0 * a1 + k0 * b1
        H[2] += j0 * a2 + k0 * b2
        H[3] += j1 * a1 + k1 * b1
        H[4] += j1 * a2 + k1 * b2
        H[5] += j2 * a2 + k2 * b2
        g[0] += w * (j0 * q0 + k0 * q1)
        g[1] += w * (j1 * q0 + k1 * q1)
        g[2] += w * (j2 * q0 + k2 * q1)
    return cost


@kernel
def _invert_packed(H, out) -> bool:
    """out (6,) = the inverse of the packed symmetric 3x3 H (6,) (adjugate); False (out untouched) if H is
    singular to working precision."""
    a00, a01, a02, a11, a12, a22 = H[0], H[1], H[2], H[3], H[4], H[5]
    c00, c01, c02 = a11 * a22 - a12 * a12, a02 * a12 - a01 * a22, a01 * a12 - a02 * a11
    c11, c12, c22 = a00 * a22 - a02 * a02, a01 * a02 - a00 * a12, a00 * a11 - a01 * a01
    det = a00 * c00 + a01 * c01 + a02 * c02
    scale = abs(a00 * a11 * a22)
    if not abs(det) > 1e-12 * (scale if scale > 0 else 1.0):
        return False
    inv_det = 1.0 / det
    out[0], out[1], out[2] = c00 * inv_det, c01 * inv_det, c02 * inv_det
    out[3], out[4], out[5] = c11 * inv_det, c12 * inv_det, c22 * inv_det
    return True


@kernel
def _refine(X, uv, info, use, proj, K, dist, loss: int, scale: float, iterations: int, tolerance: float, H, g,
            d2, trial, d2t) -> float:
    """Gauss-Newton / IRLS from X to the minimum of the robust Mahalanobis cost (``_normal_equations``) over the
    used views; X, H, d2 and the cost returned end as those of the last accepted point. A step that raises the
    cost is halved (at most _STEP_HALVINGS times, then the iteration ends); a step shorter than `tolerance` (m)
    ends it. trial (21,), d2t (2, C): scratch."""
    Xt, Ht, gt, inverse, step = trial[0:3], trial[3:9], trial[9:12], trial[12:18], trial[18:21]
    cost = _normal_equations(X, uv, info, use, proj, K, dist, loss, scale, H, g, d2)
    if not cost < np.inf:   # behind a camera: left there, to be rejected
        return cost
    for _ in range(iterations):
        if not _invert_packed(H, inverse):
            return cost
        step[0] = -(inverse[0] * g[0] + inverse[1] * g[1] + inverse[2] * g[2])
        step[1] = -(inverse[1] * g[0] + inverse[3] * g[1] + inverse[4] * g[2])
        step[2] = -(inverse[2] * g[0] + inverse[4] * g[1] + inverse[5] * g[2])
        length = math.sqrt(step[0] * step[0] + step[1] * step[1] + step[2] * step[2])
        if not math.isfinite(length):
            return cost
        t = 1.0
        for _ in range(_STEP_HALVINGS + 1):
            for e in range(3):
                Xt[e] = X[e] + t * step[e]
            new_cost = _normal_equations(Xt, uv, info, use, proj, K, dist, loss, scale, Ht, gt, d2t)
            if new_cost <= cost:
                break
            t *= 0.5
        if not new_cost <= cost:
            return cost
        cost = new_cost
        _copy(X, Xt)
        _copy(H, Ht)
        _copy(g, gt)
        _copy(d2[0], d2t[0])
        _copy(d2[1], d2t[1])
        if t * length < tolerance:
            return cost
    return cost


@kernel
def _unscented(X, xn, use, n: int, conf_pj, cov_pj, proj, K, dist, M, kappa: float, mean, out, sigma, Ms,
               without, with_x) -> None:
    """The paper method's UT: mean (3,) and packed covariance out (6,) of the weighted DLT whose normal matrix
    over the used views is M, X its solution (see the module docstring, step 4)."""
    C = len(use)
    lam = 2.0 * n + kappa
    root = math.sqrt(lam)
    for c in range(C):
        if not use[c]:
            continue
        a, b, cc, d = inverse_pixel_jacobian(xn[c, 0], xn[c, 1], K[c], dist[c])
        sxx, sxy, syy = cov_pj[c, 0], cov_pj[c, 1], cov_pj[c, 2]
        nxx = a * a * sxx + 2.0 * a * b * sxy + b * b * syy  # A S A^T, A = J^-1 = [[a, b], [cc, d]]
        nxy = a * cc * sxx + (a * d + b * cc) * sxy + b * d * syy
        nyy = cc * cc * sxx + 2.0 * cc * d * sxy + d * d * syy
        l11 = math.sqrt(max(nxx, 0.0))  # lower Cholesky factor, PSD-clipped
        l21 = nxy / l11 if l11 > 0 else 0.0
        l22 = math.sqrt(max(nyy - l21 * l21, 0.0))
        x, y, w = xn[c, 0], xn[c, 1], conf_pj[c]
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
    for e in range(3):
        mean[e] = w0 * X[e]
    for k in range(4):
        for c in range(C):
            if use[c]:
                for e in range(3):
                    mean[e] += ws * sigma[k * C + c, e]
    out[:] = 0.0
    _add_outer(out, w0, X, mean)
    for k in range(4):
        for c in range(C):
            if use[c]:
                _add_outer(out, ws, sigma[k * C + c], mean)


@kernel
def _argmax_used(values, use) -> int:
    """Index of the largest of values (C,) among the used views (the first used one if none is larger)."""
    best, largest = -1, -np.inf
    for c in range(len(use)):
        if use[c] and (best < 0 or values[c] > largest):
            best, largest = c, values[c]
    return best


@kernel
def _accepted(X, use, n: int, uv, proj, K, dist, min_views: int, outlier_px: float) -> bool:
    """Whether a joint at X from its n used views counts: enough views, X finite and in front of every used
    camera, and no used view reprojecting more than `outlier_px` from its detection."""
    if n < min_views:
        return False
    for c in range(len(use)):
        if use[c]:
            if not camera_point(X[0], X[1], X[2], proj[c])[2] > 0:
                return False
            if not reprojection_error(X[0], X[1], X[2], proj[c], K[c], dist[c], uv[c, 0], uv[c, 1]) <= outlier_px:
                return False
    return True


@kernel
def _triangulate(joints, conf, cov, proj, K, dist, min_conf: float, outlier_px: float, kappa: float,
                 min_views: int, method: int, loss: int, scale: float, gate: float, iterations: int,
                 tolerance: float, floor2: float, residual_scale: bool, prior_dof: float, weak_conf: float):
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
    seen = np.empty(C, dtype=np.bool_)
    M = np.empty(9)
    Ms, without, with_x = np.empty(9), np.empty(9), np.empty(9)
    X = np.empty(3)
    sigma = np.empty((4 * C, 3))    # the sigma points' DLT solutions, (direction k, view c) at k * C + c
    info, H, g, d2, d2t, trial = np.empty((C, 3)), np.empty(6), np.empty(3), np.empty((2, C)), np.empty((2, C)), np.empty(21)
    for p in range(P):
        chi2, dof = 0.0, 0.0
        for j in range(J):
            use = used[p, j]
            uv = joints[p, j]
            n = 0
            for c in range(C):
                ok = conf[p, j, c] > min(min_conf, weak_conf) if method == _MAHALANOBIS else conf[p, j, c] > min_conf
                for e in range(2):
                    ok = ok and math.isfinite(joints[p, j, c, e])
                for e in range(3):
                    ok = ok and math.isfinite(cov[p, j, c, e])
                seen[c] = ok
                use[c] = ok = ok and conf[p, j, c] > min_conf
                if ok:
                    xn[c, 0], xn[c, 1] = undistort(joints[p, j, c, 0], joints[p, j, c, 1], K[c], dist[c])
                    n += 1
            for _ in range(C):  # each pass drops at most one view; a pass that drops none ends the loop
                M.fill(0.0)
                for c in range(C):
                    if use[c]:
                        _add_view(M, proj[c], xn[c, 0], xn[c, 1], conf[p, j, c], 1.0)
                _solve(M, X)
                worst, error, nan_error = 0, -np.inf, False
                for c in range(C):
                    if use[c]:
                        e = reprojection_error(X[0], X[1], X[2], proj[c], K[c], dist[c], uv[c, 0], uv[c, 1])
                        if math.isnan(e):
                            nan_error = True
                        elif e > error:
                            worst, error = c, e
                if nan_error or not (error > outlier_px and n > 2):
                    break
                use[worst] = False
                n -= 1
            if method == _MAHALANOBIS and n >= 2 and math.isfinite(X[0] + X[1] + X[2]):
                # From the DLT's point, all seen views again: the robust loss discounts the outliers, then the
                # worst view goes while beyond `gate` sigmas (or `outlier_px`) and more than two are left.
                n = 0
                for c in range(C):
                    use[c] = seen[c]
                    if seen[c]:
                        n += 1
                        info[c, 0], info[c, 1], info[c, 2] = _information(cov[p, j, c, 0], cov[p, j, c, 1],
                                                                          cov[p, j, c, 2], floor2)
                consistent = False
                for _ in range(C):
                    cost = _refine(X, uv, info, use, proj, K, dist, loss, scale, iterations, tolerance, H, g, d2,
                                   trial, d2t)
                    if not cost < np.inf:   # behind a camera
                        break
                    worst, far = _argmax_used(d2[0], use), _argmax_used(d2[1], use)
                    beyond_gate, beyond_px = d2[0, worst] > gate * gate, d2[1, far] > outlier_px * outlier_px
                    if not n > 2:   # two views left: they agree or the joint goes
                        consistent = not (beyond_gate or beyond_px)
                        break
                    if not (beyond_gate or beyond_px):
                        consistent = True
                        break
                    use[worst if beyond_gate else far] = False
                    n -= 1
                # The covariance: the information of the views kept, unweighted (they are inliers now).
                if loss != _NO_LOSS:
                    _normal_equations(X, uv, info, use, proj, K, dist, _NO_LOSS, scale, H, g, d2)
                if not (consistent and n >= min_views and _invert_packed(H, cov3[p, j])):
                    use.fill(False)
                    continue
                _copy(points[p, j], X)
                for c in range(C):
                    if use[c]:
                        chi2 += d2[0, c]
                dof += 2.0 * n - 3.0
            else:
                if not _accepted(X, use, n, uv, proj, K, dist, min_views, outlier_px):
                    use.fill(False)
                    continue
                _unscented(X, xn, use, n, conf[p, j], cov[p, j], proj, K, dist, M, kappa, points[p, j], cov3[p, j],
                           sigma, Ms, without, with_x)
            valid[p, j] = True
            num_views[p, j] = n
            total = 0.0
            for c in range(C):
                if use[c]:
                    total += conf[p, j, c]
            mean_conf[p, j] = total / n
        if residual_scale and method == _MAHALANOBIS:
            factor = (prior_dof + chi2) / (prior_dof + dof)
            for j in range(J):
                if valid[p, j]:
                    for e in range(6):
                        cov3[p, j, e] *= factor
    return points, cov3, mean_conf, used, num_views, valid


def triangulate(rig: CameraRig, joints: np.ndarray, conf: np.ndarray, cov: np.ndarray, min_conf: float = 0.3,
                outlier_px: float = 30.0, ut_kappa: float = 0.5, min_views: int = 2,
                refinement: Refinement = Refinement()) -> Triangulated:
    """Triangulate P persons' J joints seen by the rig's C cameras.

    joints (P, J, C, 2) distorted pixels, conf (P, J, C) in [0, 1], cov (P, J, C, 3) xx, xy, yy in px^2.
    A view counts where conf > `min_conf` and its values are finite. `outlier_px` is the reprojection error
    beyond which the DLT drops the worst view and beyond which a final view rejects its joint, `ut_kappa` the
    paper method's UT kappa, `min_views` (>= 2) the fewest views a joint needs, `refinement` the method and
    its settings."""
    joints, conf, cov = (np.ascontiguousarray(a, dtype=np.float64) for a in (joints, conf, cov))
    P, J, C = conf.shape
    if joints.shape != (P, J, C, 2) or cov.shape != (P, J, C, 3) or C != len(rig):
        raise ValueError(f"triangulate: expected joints (P, J, {len(rig)}, 2), conf (P, J, {len(rig)}) and "
                         f"cov (P, J, {len(rig)}, 3), got {joints.shape}, {conf.shape}, {cov.shape}")
    if min_views < 2:
        raise ValueError(f"triangulate: min_views must be >= 2, got {min_views}")
    r = refinement.checked()
    out = _triangulate(joints, conf, cov, rig_constants(rig).projection, rig.K, rig.dist, float(min_conf),
                       float(outlier_px), float(ut_kappa), int(min_views), METHODS.index(r.method),
                       ROBUST_LOSSES.index(r.robust_loss), float(r.robust_scale), float(r.gate),
                       int(r.iterations), float(r.tolerance_m), float(r.sigma_floor_px) ** 2,
                       bool(r.residual_scale), float(r.residual_prior_dof), float(r.weak_min_conf))
    return Triangulated(*out)
