"""Skeleton model solved in numpy for all persons at once: the factor graph of ``SkeletonModel`` (gtsam),
Gauss-Newton with analytic Jacobians, batched over persons.

Why hand-written: gtsam builds and solves one graph per person from Python, ~1.2 ms a person; the graph is
tiny and has the same structure for every person, so one set of batched normal equations serves all persons.
Measured with `edgepose bench backend` on the 2-core machine (CPU ms of the skeleton stage, gtsam -> numpy,
same MPJPE): 4 cameras / 1 person 1.76 -> 1.59, 16 / 6 6.94 -> 3.01, 64 / 12 13.8 -> 5.14 (README, backend
figures). tests/test_backend_skeleton_batched.py checks it against gtsam (means within 1 mm, marginals
within 3 %).

Graph (as in ``skeleton_model``): unary Gaussian factors on the measured (or predicted) joints and
bone-length factors (|x_parent - x_child| - length) / sigma. The virtual points NECK and HIP_CENTRE are
the exact means of their two joints (gtsam ties them by a stiff factor of `link_sigma_m`; its limit), so
the unknowns are the 17 joints and a bone's end is a fixed linear combination of them. Each step solves the
Gauss-Newton system with the curvature of stretched bones added (Newton's term where it is positive
semi-definite: the short, loose face bones make plain Gauss-Newton converge only linearly) and keeps the
best of a few step lengths, so the cost never rises. The marginals invert the plain J^T J at the optimum,
as gtsam's linearised Hessian.
"""
from typing import Optional, Sequence

import numpy as np
from edgepose.proto.joints import BONES, NUM_JOINTS, VIRTUAL_POINTS, Bone

from .skeleton_model import NUM_POINTS, Skeletons, problem, skeletons

_STEP_SCALES = np.array([0.0, 1.0, 0.5, 0.25])  # 0: staying put, so that the cost never rises


class BatchedSkeletonModel:
    """The bone-length factor graph of all persons, solved by batched Gauss-Newton in numpy.

    Parameters as ``SkeletonModel``: iterations caps the steps, which stop earlier once no person's cost
    (half the chi-square) drops by more than `tolerance`; min_sigma_m floors the input standard deviations;
    unmeasured_conf_scale scales the confidence of joints known only from the prediction.
    """

    def __init__(self, bones: Sequence[Bone] = BONES, iterations: int = 5, tolerance: float = 0.01,
                 min_sigma_m: float = 0.005, unmeasured_conf_scale: float = 0.5):
        if iterations < 1:
            raise ValueError(f"skeleton_model.iterations is {iterations!r}: expected an integer >= 1")
        if min_sigma_m <= 0:
            raise ValueError(f"min_sigma_m is {min_sigma_m!r}: must be > 0")
        self.iterations = int(iterations)
        self.tolerance = float(tolerance)
        self.min_sigma_m = float(min_sigma_m)
        self.unmeasured_conf_scale = float(unmeasured_conf_scale)
        bones = tuple(bones)
        points = np.zeros((NUM_POINTS, NUM_JOINTS))  # every point as a combination of the joints
        points[np.arange(NUM_JOINTS), np.arange(NUM_JOINTS)] = 1.0
        for v, ends in VIRTUAL_POINTS.items():
            points[v, list(ends)] = 0.5
        ends = np.array([b.parent for b in bones]), np.array([b.child for b in bones])
        self._uses = (points[ends[0]] != 0) | (points[ends[1]] != 0)  # (B, J) the joints a bone depends on
        self._bone = points[ends[0]] - points[ends[1]]  # (B, J): bone vector = _bone @ joints
        self._bone_outer = (self._bone[:, :, None] * self._bone[:, None, :]).reshape(len(bones), -1)
        self._length = np.array([b.length_m for b in bones])
        self._inv_sigma = 1.0 / np.array([b.sigma_m for b in bones])

    def fit(self, joints: np.ndarray, cov: np.ndarray, conf: np.ndarray, prior_joints: Optional[np.ndarray] = None,
            prior_cov: Optional[np.ndarray] = None, prior_conf: Optional[np.ndarray] = None) -> Skeletons:
        """Same inputs and output as ``SkeletonModel.fit``."""
        prob = problem(joints, cov, conf, prior_joints, prior_cov, prior_conf, min_sigma_m=self.min_sigma_m,
                       unmeasured_conf_scale=self.unmeasured_conf_scale)
        P, J = prob.present.shape
        # A bone counts when every joint it depends on is in the graph; its whitening is 0 otherwise.
        weight = (prob.present.astype(np.float64).dot(self._uses.T) == self._uses.sum(1)) * self._inv_sigma
        # The unary factors are linear: gradient A x - c with A their information (P, 3J, 3J). Joints off
        # the graph get an identity block and c = their start, so they stay put.
        x = np.where(prob.present[..., None], prob.start, 0.0)
        unary = np.linalg.inv(np.where(prob.present[..., None, None], prob.cov, np.eye(3)))
        c = np.matmul(unary, np.where(prob.present[..., None], prob.mean, x)[..., None]).reshape(P, 3 * NUM_JOINTS)
        A = np.zeros((P, J, 3, J, 3))
        A[:, np.arange(J), :, np.arange(J), :] = unary.transpose(1, 0, 2, 3)
        A = A.reshape(P, 3 * J, 3 * J)
        x = x.reshape(P, 3 * NUM_JOINTS)
        for _ in range(self.iterations):
            H, g = self._normal_equations(x, A, c, weight, newton=True)
            step = np.linalg.solve(H, -g[..., None])[..., 0]
            trials = x + _STEP_SCALES[:, None, None] * step  # (S, P, 3J)
            cost = self._cost(trials, A, c, weight)
            best = np.argmin(cost, axis=0)
            x = trials[best, np.arange(P)]
            if 0.5 * (cost[0] - cost[best, np.arange(P)]).max(initial=0.0) < self.tolerance:
                break
        H, _ = self._normal_equations(x, A, c, weight)
        return skeletons(prob, x.reshape(P, J, 3), H)

    def _bones(self, x: np.ndarray):
        """Bone vectors (..., P, B, 3) and lengths (..., P, B) of joints x (..., P, 3J)."""
        delta = np.matmul(self._bone, x.reshape(x.shape[:-1] + (NUM_JOINTS, 3)))
        return delta, np.sqrt(np.einsum("...i,...i->...", delta, delta))

    def _cost(self, x, A, c, weight):
        """Chi-square (..., P) of joints x (..., P, 3J), up to a constant per person."""
        quadratic = np.einsum("...pi,...pi->...p", x, np.matmul(A, x[..., None])[..., 0] - 2.0 * c)
        _, length = self._bones(x)
        return quadratic + np.square((length - self._length) * weight).sum(axis=-1)

    def _normal_equations(self, x, A, c, weight, newton: bool = False):
        """System at joints x (P, 3J): information H (P, 3J, 3J) = J^T J (with `newton`, plus the curvature
        r w (I - u u^T) / |d| of the stretched bones) and gradient g (P, 3J)."""
        P = len(x)
        delta, length = self._bones(x)
        inv_length = 1.0 / np.maximum(length, 1e-9)
        jac = delta * (weight * inv_length)[..., None]  # (P, B, 3): d residual / d bone vector
        residual = (length - self._length) * weight
        outer = jac[..., :, None] * jac[..., None, :]  # (P, B, 3, 3)
        if newton:
            unit = delta * inv_length[..., None]
            curvature = np.maximum(residual, 0.0) * weight * inv_length
            outer += curvature[..., None, None] * (np.eye(3) - unit[..., :, None] * unit[..., None, :])
        bone_h = np.matmul(outer.reshape(P, len(self._length), 9).transpose(0, 2, 1), self._bone_outer)  # (P, 9, J*J)
        H = A + bone_h.reshape(P, 3, 3, NUM_JOINTS, NUM_JOINTS).transpose(0, 3, 1, 4, 2).reshape(A.shape)
        g = np.matmul(self._bone.T, jac * residual[..., None]).reshape(P, 3 * NUM_JOINTS)
        return H, g + np.matmul(A, x[..., None])[..., 0] - c
