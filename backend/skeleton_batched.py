"""Skeleton model solved by compiled Gauss-Newton over all persons: the factor graph of ``SkeletonModel``
(gtsam), with analytic Jacobians and a sparse Cholesky factorisation per person (numba kernels).

Why hand-written: gtsam builds and solves one graph per person from Python, ~1.2 ms a person; the graph is
tiny and has the same structure for every person, and as a compiled loop over persons its normal equations
(51 x 51, block-sparse) take a few microseconds. Measured with `edgepose bench backend` on the 2-core machine
(CPU ms of the skeleton stage, which includes the tracks' predictions it is warm-started from; batched numpy
-> these kernels, runs alternating, load 3-4.5, same MPJPE): 4 cameras / 1 person 1.60 -> 0.14, 16 / 6
2.93 -> 0.52, 64 / 12 4.73 -> 0.99 (gtsam: 1.76, 6.94, 13.8 on a quiet machine). tests/test_backend_skeleton_batched.py
checks it against gtsam (means within 1 mm, marginals within 3 %).

Graph (as in ``skeleton_model``): unary Gaussian factors on the measured (or predicted) joints and
bone-length factors (|x_parent - x_child| - length) / sigma, length and sigma per person (the tracks' learned
bones, ``bone_lengths``, or the population's). The virtual points NECK and HIP_CENTRE are
the exact means of their two joints (gtsam ties them by a stiff factor of `link_sigma_m`; its limit), so
the unknowns are the 17 joints and a bone's end is a fixed linear combination of them. Each step solves the
Gauss-Newton system with the curvature of stretched bones added (Newton's term where it is positive
semi-definite: the short, loose face bones make plain Gauss-Newton converge only linearly) and keeps the
best of a few step lengths, so the cost never rises. The marginals invert the plain J^T J at the optimum,
as gtsam's linearised Hessian.

The system is factorised with the joints in reverse COCO order (ankles, knees, ... nose): the bone graph is
a tree but for the torso, whose four joints the NECK-HIP_CENTRE bone couples anyway, so in that order the
Cholesky factor has no fill-in and the factorisation skips the structural zeros (any order gives the same
result up to rounding; this one keeps it cheap).
"""
from typing import Optional, Sequence

import numpy as np
from edgepose.proto.joints import BONES, NUM_JOINTS, VIRTUAL_POINTS, Bone

from .covariances import inverse3
from .jit import kernel
from .skeleton_model import NUM_POINTS, BoneLengths, Skeletons, person_bones, problem, skeletons

_STEP_SCALES = np.array([1.0, 0.5, 0.25])  # tried after staying put (0), so that the cost never rises


class BatchedSkeletonModel:
    """The bone-length factor graph of all persons, solved by Gauss-Newton in compiled kernels.

    Parameters as ``SkeletonModel``: iterations caps the steps, which stop earlier once no person's cost
    (half the chi-square) drops by more than `tolerance`; min_sigma_m floors the input standard deviations;
    unmeasured_conf_scale scales the confidence of joints known only from the prediction; motion_prior
    makes the prediction a factor on measured joints too, combined by motion_fusion.
    """

    def __init__(self, bones: Sequence[Bone] = BONES, iterations: int = 5, tolerance: float = 0.01,
                 min_sigma_m: float = 0.005, unmeasured_conf_scale: float = 0.5, motion_prior: bool = True,
                 motion_fusion: str = "intersection"):
        if iterations < 1:
            raise ValueError(f"skeleton_model.iterations is {iterations!r}: expected an integer >= 1")
        if min_sigma_m <= 0:
            raise ValueError(f"min_sigma_m is {min_sigma_m!r}: must be > 0")
        self.iterations = int(iterations)
        self.tolerance = float(tolerance)
        self.min_sigma_m = float(min_sigma_m)
        self.unmeasured_conf_scale = float(unmeasured_conf_scale)
        self.motion_prior = bool(motion_prior)
        self.motion_fusion = motion_fusion
        bones = tuple(bones)
        points = np.zeros((NUM_POINTS, NUM_JOINTS))  # every point as a combination of the joints
        points[np.arange(NUM_JOINTS), np.arange(NUM_JOINTS)] = 1.0
        for v, ends in VIRTUAL_POINTS.items():
            points[v, list(ends)] = 0.5
        parents, children = [b.parent for b in bones], [b.child for b in bones]
        uses = (points[parents] != 0) | (points[children] != 0)  # (B, J) the joints a bone depends on
        coefficients = points[parents] - points[children]  # (B, J): bone vector = coefficients @ joints
        # Sparse rows: bone b's vector is sum_k _coef[b, k] x[_joints[b, k]] over its _count[b] joints.
        self._count = uses.sum(axis=1).astype(np.int64)
        self._joints = np.zeros((len(bones), max(self._count.max(initial=0), 1)), dtype=np.int64)
        self._coef = np.zeros(self._joints.shape)
        for b, row in enumerate(uses):
            used = np.flatnonzero(row)
            self._joints[b, :len(used)], self._coef[b, :len(used)] = used, coefficients[b, used]
        self._length = np.array([b.length_m for b in bones], dtype=np.float64)
        self._sigma = np.array([b.sigma_m for b in bones], dtype=np.float64)
        self._block = np.arange(NUM_JOINTS)[::-1].copy()  # joint -> its block of the system: reverse order
        self._rows, self._counts = _factor_pattern(uses, self._block)

    def fit(self, joints: np.ndarray, cov: np.ndarray, conf: np.ndarray, prior_joints: Optional[np.ndarray] = None,
            prior_cov: Optional[np.ndarray] = None, prior_conf: Optional[np.ndarray] = None,
            bones: Optional[BoneLengths] = None) -> Skeletons:
        """Same inputs and output as ``SkeletonModel.fit``."""
        prob = problem(joints, cov, conf, prior_joints, prior_cov, prior_conf, min_sigma_m=self.min_sigma_m,
                       unmeasured_conf_scale=self.unmeasured_conf_scale, motion_prior=self.motion_prior,
                       motion_fusion=self.motion_fusion)
        length, sigma = person_bones(bones, self._length, self._sigma, len(prob.present))
        solved, marginals = _gauss_newton(prob.mean, prob.cov, prob.start, prob.present, self._joints, self._coef,
                                          self._count, length, 1.0 / sigma, self._block, self._rows,
                                          self._counts, _STEP_SCALES, self.iterations, self.tolerance)
        return skeletons(prob, solved, marginals)


def _factor_pattern(uses: np.ndarray, block: np.ndarray):
    """Where the Cholesky factor of the system can be nonzero, whatever the values: for each column k the
    rows below the diagonal, rows[k, :counts[k]] ascending. Blocks are coupled where a bone uses both joints
    (uses (B, J)); eliminating a block couples all its later neighbours (the fill-in)."""
    J = len(block)
    coupled = np.zeros((J, J), dtype=bool)   # in block order
    for row in uses:
        used = block[np.flatnonzero(row)]
        coupled[np.ix_(used, used)] = True
    for q in range(J):
        later = np.flatnonzero(coupled[q, q + 1:]) + q + 1
        coupled[np.ix_(later, later)] = True
    n = 3 * J
    rows, counts = np.zeros((n, n), dtype=np.int64), np.zeros(n, dtype=np.int64)
    for k in range(n):
        q = k // 3
        below = [i for i in range(k + 1, 3 * q + 3)]
        below += [3 * r + a for r in np.flatnonzero(coupled[q, q + 1:]) + q + 1 for a in range(3)]
        counts[k] = len(below)
        rows[k, :len(below)] = below
    return rows, counts


@kernel
def _gauss_newton(mean, cov, start, present, bone_joints, bone_coef, bone_count, length, inv_sigma, block,
                  rows, counts, scales, iterations, tolerance):
    """Solved joints (P, J, 3) and marginal covariances (P, J, 3, 3) of every person's graph, with the bone
    lengths and inverse sigmas (P, B) of each person.

    The unary factors are linear: gradient A x - c with A their information, block diagonal. Joints off
    the graph get an identity block and c = 0 at x = 0, so they stay put. A bone counts when every joint it
    depends on is in the graph. All persons step together until none gains more than `tolerance`."""
    P, J = present.shape
    n, B = 3 * J, length.shape[1]
    x, c = np.zeros((P, J, 3)), np.zeros((P, J, 3))
    unary = np.zeros((P, J, 3, 3))
    weight = np.zeros((P, B))
    for p in range(P):
        for j in range(J):
            if present[p, j]:
                x[p, j] = start[p, j]
                inverse3(cov[p, j], unary[p, j])
                for a in range(3):
                    c[p, j, a] = (unary[p, j, a, 0] * mean[p, j, 0] + unary[p, j, a, 1] * mean[p, j, 1]
                                  + unary[p, j, a, 2] * mean[p, j, 2])
            else:
                for a in range(3):
                    unary[p, j, a, a] = 1.0
        for b in range(B):
            used = True
            for k in range(bone_count[b]):
                used = used and present[p, bone_joints[b, k]]
            if used:
                weight[p, b] = inv_sigma[p, b]
    H, g, step = np.empty((n, n)), np.empty(n), np.empty(n)
    trial = np.empty((J, 3))
    for _ in range(iterations):
        gain = 0.0
        for p in range(P):
            _normal_equations(x[p], unary[p], c[p], weight[p], bone_joints, bone_coef, bone_count, length[p],
                              block, True, H, g)
            _cholesky(H, rows, counts)
            step[:] = -g
            _cholesky_solve(H, rows, counts, step)
            here = _cost(x[p], unary[p], c[p], weight[p], bone_joints, bone_coef, bone_count, length[p])
            best, best_scale = here, 0.0
            for scale in scales:
                for j in range(J):
                    for a in range(3):
                        trial[j, a] = x[p, j, a] + scale * step[3 * block[j] + a]
                cost = _cost(trial, unary[p], c[p], weight[p], bone_joints, bone_coef, bone_count, length[p])
                if cost < best:
                    best, best_scale = cost, scale
            for j in range(J):
                for a in range(3):
                    x[p, j, a] = x[p, j, a] + best_scale * step[3 * block[j] + a]
            gain = max(gain, here - best)
        if 0.5 * gain < tolerance:
            break
    marginals, S = np.zeros((P, J, 3, 3)), np.zeros((n, n))
    for p in range(P):
        _normal_equations(x[p], unary[p], c[p], weight[p], bone_joints, bone_coef, bone_count, length[p], block,
                          False, H, g)
        _cholesky(H, rows, counts)
        _selected_inverse(H, rows, counts, S)
        for j in range(J):
            q = 3 * block[j]
            for a in range(3):
                for b in range(a + 1):
                    marginals[p, j, a, b] = marginals[p, j, b, a] = S[q + a, q + b]
    return x, marginals


@kernel
def _bone_vector(x, joints, coef, count, delta):
    """Bone vector of joints x (J, 3) into delta (3,); returns its length."""
    for a in range(3):
        total = 0.0
        for k in range(count):
            total += coef[k] * x[joints[k], a]
        delta[a] = total
    return np.sqrt(delta[0] * delta[0] + delta[1] * delta[1] + delta[2] * delta[2])


@kernel
def _cost(x, unary, c, weight, bone_joints, bone_coef, bone_count, length):
    """Chi-square of one person's joints x (J, 3), up to a constant."""
    total = 0.0
    for j in range(x.shape[0]):
        for a in range(3):
            total += x[j, a] * (unary[j, a, 0] * x[j, 0] + unary[j, a, 1] * x[j, 1] + unary[j, a, 2] * x[j, 2]
                                - 2.0 * c[j, a])
    delta = np.empty(3)
    for b in range(len(length)):
        if weight[b] != 0.0:
            residual = (_bone_vector(x, bone_joints[b], bone_coef[b], bone_count[b], delta) - length[b]) * weight[b]
            total += residual * residual
    return total


@kernel
def _normal_equations(x, unary, c, weight, bone_joints, bone_coef, bone_count, length, block, newton, H, g):
    """One person's system at joints x (J, 3) into H (3J, 3J), in block order: the information J^T J (with
    `newton`, plus the curvature r w (I - u u^T) / |d| of the stretched bones), and the gradient g (3J,)."""
    H[:] = 0.0
    for j in range(x.shape[0]):
        q = 3 * block[j]
        for a in range(3):
            g[q + a] = unary[j, a, 0] * x[j, 0] + unary[j, a, 1] * x[j, 1] + unary[j, a, 2] * x[j, 2] - c[j, a]
            for e in range(3):
                H[q + a, q + e] = unary[j, a, e]
    delta, jac, outer = np.empty(3), np.empty(3), np.empty((3, 3))
    for b in range(len(length)):
        w = weight[b]
        if w == 0.0:
            continue
        d = _bone_vector(x, bone_joints[b], bone_coef[b], bone_count[b], delta)
        inv_length = 1.0 / max(d, 1e-9)
        for a in range(3):
            jac[a] = delta[a] * (w * inv_length)   # d residual / d bone vector
        residual = (d - length[b]) * w
        curvature = max(residual, 0.0) * w * inv_length if newton else 0.0
        for a in range(3):
            for e in range(3):
                unit = delta[a] * inv_length * (delta[e] * inv_length)
                outer[a, e] = jac[a] * jac[e] + curvature * ((1.0 if a == e else 0.0) - unit)
        for k in range(bone_count[b]):
            qk, ck = 3 * block[bone_joints[b, k]], bone_coef[b, k]
            for a in range(3):
                g[qk + a] += ck * (jac[a] * residual)
            for m in range(bone_count[b]):
                qm, cm = 3 * block[bone_joints[b, m]], ck * bone_coef[b, m]
                for a in range(3):
                    for e in range(3):
                        H[qk + a, qm + e] += cm * outer[a, e]


@kernel
def _cholesky(H, rows, counts):
    """In place lower Cholesky factor L of the positive definite H (n, n) on the pattern of
    ``_factor_pattern`` (the rest of H is not read; its upper triangle is left as it was)."""
    for k in range(H.shape[0]):
        d = np.sqrt(H[k, k])
        H[k, k] = d
        for a in range(counts[k]):
            H[rows[k, a], k] /= d
        for a in range(counts[k]):
            i = rows[k, a]
            lik = H[i, k]
            for b in range(a + 1):
                H[i, rows[k, b]] -= lik * H[rows[k, b], k]


@kernel
def _selected_inverse(L, rows, counts, S):
    """The entries of (L L^T)^-1 on the pattern of the factor L (its lower triangle and diagonal) into S,
    by the Takahashi recurrence from the last column back: the marginals' diagonal blocks without the
    dense inverse (a tenth of the work here)."""
    for k in range(L.shape[0] - 1, -1, -1):
        inverse = 1.0 / L[k, k]
        diagonal = inverse * inverse
        for a in range(counts[k]):
            i = rows[k, a]
            total = 0.0
            for b in range(counts[k]):
                m = rows[k, b]
                total += (S[i, m] if i >= m else S[m, i]) * L[m, k]
            S[i, k] = -inverse * total
        for a in range(counts[k]):
            diagonal -= inverse * L[rows[k, a], k] * S[rows[k, a], k]
        S[k, k] = diagonal


@kernel
def _cholesky_solve(L, rows, counts, y):
    """y <- (L L^T)^-1 y for the factor of ``_cholesky``."""
    n = L.shape[0]
    for k in range(n):
        y[k] /= L[k, k]
        for i in rows[k, :counts[k]]:
            y[i] -= L[i, k] * y[k]
    for k in range(n - 1, -1, -1):
        total = y[k]
        for i in rows[k, :counts[k]]:
            total -= L[i, k] * y[i]
        y[k] = total / L[k, k]
