"""Epipolar pair costs between 2D person detections, the association's measure of "the same person?" across
views (``association``): each detection's confident joints undistorted to normalised image coordinates, then
per pair of detections in different cameras the mean symmetric point-to-epipolar-line distance over the
joints both see. Compiled (``jit.kernel``) and computed once per frame set for every pair that matters."""
import math

import numpy as np
from edgepose.proto.camera import CameraRig

from .camera_kernels import undistort
from .jit import kernel
from .rig_constants import rig_constants


@kernel
def normalised_detections(joints, conf, cams, K, dist, min_conf: float):
    """Homogeneous normalised joints x (D, J, 3) of distorted pixels joints (D, J, 2) seen by rig cameras
    cams (D,), zero vectors where not confident, and the confident-joint mask (D, J): conf > min_conf and
    finite."""
    D, J = conf.shape
    x = np.zeros((D, J, 3))
    mask = np.zeros((D, J), dtype=np.bool_)
    for d in range(D):
        c = cams[d]
        for j in range(J):
            u, v = joints[d, j, 0], joints[d, j, 1]
            if conf[d, j] > min_conf and math.isfinite(u) and math.isfinite(v):
                mask[d, j] = True
                x[d, j, 0], x[d, j, 1] = undistort(u, v, K[c], dist[c])
                x[d, j, 2] = 1.0
    return x, mask


@kernel
def _half_inverse_norms(E, xt, first: int, stop: int, out) -> None:
    """out[j, i] = 1 / (2 |first two coefficients of the epipolar line E x|) (at most 5e11) of joint j of
    detection first + i, xt (3, J, D) the joints' homogeneous coordinates."""
    for j in range(xt.shape[1]):
        for i in range(stop - first):
            x0, x1, x2 = xt[0, j, first + i], xt[1, j, first + i], xt[2, j, first + i]
            l0, l1 = E[0, 0] * x0 + E[0, 1] * x1 + E[0, 2] * x2, E[1, 0] * x0 + E[1, 1] * x1 + E[1, 2] * x2
            out[j, i] = 0.5 / max(math.sqrt(l0 * l0 + l1 * l1), 1e-12)


@kernel
def pair_costs(x, mask, cams, E, min_common: int, overlap, active):
    """``epipolar_costs`` of the active detections (active (D,)) against all: rows (U, D), U active, and
    each detection's row slot (D,) (-1 where not active), so that the cost of a and b is rows[slot[a], b]
    for an active a (pairs of two claimed detections are never needed, and a dense D x D matrix alone costs
    as much as the rest at 128 cameras); over the camera pairs that overlap (overlap (C, C)), inf between
    cameras that do not (no hypothesis may hold both), NaN elsewhere. Detections of one camera in runs of consecutive
    indices (any order of runs). The numerator x_b^T E x_a is the same for both distances of a pair, so each
    pair costs one line-point product per joint, times the sum of the two lines' inverse norms (those of the
    second run's detections formed once per pair of runs). Joints outermost, the second run's detections
    innermost: that loop vectorises when long enough (16 and more, as LLVM unrolls it). An active detection
    with fewer than min_common confident joints can have no cost (its row stays NaN) and is not computed:
    with realistic detections (partly hidden, far people) those are most of the ones the tracks leave."""
    D, J = mask.shape
    useful = np.zeros(D, dtype=np.bool_)   # active and with enough confident joints to have a cost at all
    for d in range(D):
        useful[d] = active[d] and mask[d].sum() >= min_common
    slot = np.full(D, -1)
    U = 0
    for d in range(D):
        if active[d]:
            slot[d] = U
            U += 1
    rows = np.full((U, D), np.nan)
    starts = np.zeros(D + 1, dtype=np.int64)  # the runs: starts[r]:starts[r + 1], r < runs
    runs, longest = 0, 0
    for d in range(1, D + 1):
        if d == D or cams[d] != cams[d - 1]:
            runs += 1
            starts[runs] = d
            longest = max(longest, d - starts[runs - 1])
    run_useful = np.zeros(runs, dtype=np.bool_)
    for r in range(runs):
        for d in range(starts[r], starts[r + 1]):
            run_useful[r] = run_useful[r] or useful[d]
    xt = np.zeros((3, J, D))  # coordinate, joint, detection
    weight = np.zeros((J, D))
    for d in range(D):
        for j in range(J):
            weight[j, d] = 1.0 if mask[d, j] else 0.0
            for e in range(3):
                xt[e, j, d] = x[d, j, e]
    inv_b = np.empty((J, longest))
    total, count = np.empty(longest), np.empty(longest)
    for ra in range(runs):
        a0, a1 = starts[ra], starts[ra + 1]
        for rb in range(ra + 1, runs):
            b0, b1 = starts[rb], starts[rb + 1]
            ca, cb = cams[a0], cams[b0]
            if ca == cb:
                continue
            if not overlap[ca, cb]:  # no person is seen by both cameras
                for a in range(a0, a1):
                    if active[a]:
                        rows[slot[a], b0:b1] = np.inf
                for b in range(b0, b1):
                    if active[b]:
                        rows[slot[b], a0:a1] = np.inf
                continue
            if not (run_useful[ra] or run_useful[rb]):
                continue
            Eab = E[ca, cb]
            _half_inverse_norms(Eab.T, xt, b0, b1, inv_b)  # of the lines of b in a's camera
            nb = b1 - b0
            for a in range(a0, a1):
                if not (useful[a] or run_useful[rb]):
                    continue
                total[:nb] = 0.0
                count[:nb] = 0.0
                for j in range(J):
                    x0, x1, x2 = xt[0, j, a], xt[1, j, a], xt[2, j, a]
                    l0 = Eab[0, 0] * x0 + Eab[0, 1] * x1 + Eab[0, 2] * x2  # the line of a in b's camera
                    l1 = Eab[1, 0] * x0 + Eab[1, 1] * x1 + Eab[1, 2] * x2
                    l2 = Eab[2, 0] * x0 + Eab[2, 1] * x1 + Eab[2, 2] * x2
                    inv_a, wa = 0.5 / max(math.sqrt(l0 * l0 + l1 * l1), 1e-12), weight[j, a]
                    if useful[a]:
                        for i in range(nb):
                            b = b0 + i
                            total[i] += abs(l0 * xt[0, j, b] + l1 * xt[1, j, b] + l2 * xt[2, j, b]) * (inv_a + inv_b[j, i])
                            count[i] += wa * weight[j, b]
                    else:   # only the active detections of b: few where the tracks claimed most
                        for i in range(nb):
                            b = b0 + i
                            if useful[b]:
                                total[i] += abs(l0 * xt[0, j, b] + l1 * xt[1, j, b] + l2 * xt[2, j, b]) * (inv_a + inv_b[j, i])
                                count[i] += wa * weight[j, b]
                for i in range(nb):
                    if count[i] >= min_common:
                        value = total[i] / max(count[i], 1.0)
                        if useful[a]:
                            rows[slot[a], b0 + i] = value
                        if useful[b0 + i]:
                            rows[slot[b0 + i], a] = value
    return rows, slot


@kernel
def detection_pair_cost(x, mask, a: int, b: int, Eab, min_common: int) -> float:
    """The ``epipolar_costs`` entry of detections a and b (cameras with essential matrix Eab), NaN where they
    share fewer than min_common confident joints: the same arithmetic as ``pair_costs``, pair by pair."""
    total, count = 0.0, 0
    for j in range(mask.shape[1]):
        if not (mask[a, j] and mask[b, j]):
            continue
        xa0, xa1, xa2 = x[a, j, 0], x[a, j, 1], x[a, j, 2]
        xb0, xb1, xb2 = x[b, j, 0], x[b, j, 1], x[b, j, 2]
        l0 = Eab[0, 0] * xa0 + Eab[0, 1] * xa1 + Eab[0, 2] * xa2
        l1 = Eab[1, 0] * xa0 + Eab[1, 1] * xa1 + Eab[1, 2] * xa2
        l2 = Eab[2, 0] * xa0 + Eab[2, 1] * xa1 + Eab[2, 2] * xa2
        m0 = Eab[0, 0] * xb0 + Eab[1, 0] * xb1 + Eab[2, 0] * xb2   # the line of b in a's camera
        m1 = Eab[0, 1] * xb0 + Eab[1, 1] * xb1 + Eab[2, 1] * xb2
        inv = 0.5 / max(math.sqrt(l0 * l0 + l1 * l1), 1e-12) + 0.5 / max(math.sqrt(m0 * m0 + m1 * m1), 1e-12)
        total += abs(l0 * xb0 + l1 * xb1 + l2 * xb2) * inv
        count += 1
    return total / count if count >= min_common else np.nan


def epipolar_costs(rig: CameraRig, cams: np.ndarray, x: np.ndarray, mask: np.ndarray,
                   min_common: int = 3) -> np.ndarray:
    """Symmetric pairwise costs (D, D) between all detections, NaN within a camera or where not comparable.

    cams (D,) each detection's rig camera; x (D, J, 3) homogeneous normalised joints, zero vectors where not
    confident; mask (D, J) the confident joints. Cost = mean over joints confident in both of
    (d(x_b, E x_a) + d(x_a, E^T x_b)) / 2, d the point-to-line distance in normalised coordinates and E the
    essential matrix between the two cameras (``CameraRig.essential_matrices``). Fastest with each camera's
    detections consecutive (as ``associate`` stacks them)."""
    cams = np.ascontiguousarray(cams, dtype=np.int64)
    x = np.ascontiguousarray(x, dtype=np.float64)
    mask = np.ascontiguousarray(mask, dtype=bool)
    D = len(cams)
    if x.shape[:1] + x.shape[2:] != (D, 3) or mask.shape != x.shape[:2] or not np.all((cams >= 0) & (cams < len(rig))):
        raise ValueError(f"epipolar_costs: expected cams (D,) in [0, {len(rig)}), x (D, J, 3) and mask (D, J), "
                         f"got {cams.shape}, {x.shape} and {mask.shape}")
    return pair_costs(x, mask, cams, rig_constants(rig).essential, int(min_common),
                       np.ones((len(rig), len(rig)), dtype=bool), np.ones(D, dtype=bool))[0]
