"""Cross-view association of 2D person detections (Tanke et al., iterative greedy matching; DESIGN.md 5).

Hypotheses are seeded with the first view's detections. Each next view is matched against all hypotheses
at once: the cost of (hypothesis, detection) is the mean, over the hypothesis' member detections that share
at least `min_common` confident joints with the detection, of the mean symmetric point-to-epipolar-line
distance over those joints, in normalised image coordinates. Pairs above `gate` are vetoed, the Hungarian
method (scipy) picks the assignment, and unmatched detections start new hypotheses. An optional second
pass re-matches each view against the hypotheses of all other views and merges fragments. Hypotheses seen in
at least `min_views` views are the output. All pairwise costs are computed once, for all views together.
"""
from typing import Sequence

import numpy as np
from edgepose.proto.camera import CameraRig, undistort_points
from scipy.optimize import linear_sum_assignment

from .rig_constants import rig_constants


def epipolar_costs(rig: CameraRig, cams: np.ndarray, x: np.ndarray, mask: np.ndarray, min_common: int = 3,
                   max_elements: int = 1 << 15) -> np.ndarray:
    """Symmetric pairwise costs (D, D) between all detections, NaN within a camera or where not comparable.

    cams (D,) each detection's rig camera; x (D, J, 3) homogeneous normalised joints, zero vectors where not
    confident; mask (D, J) the confident joints. Cost = mean over joints confident in both of
    (d(x_b, E x_a) + d(x_a, E^T x_b)) / 2, d the point-to-line distance in normalised coordinates and E the
    essential matrix between the two cameras (``CameraRig.essential_matrices``).

    Formulated for all pairs at once (per-view blocks cost mostly numpy call overhead and tiny batched
    products): each joint's viewing ray in Plücker coordinates (r, m) = (R^T x, centre x r), a fixed linear
    map of x per camera, in which the epipolar numerator x_b^T E x_a is the reciprocal product
    r_a . m_b + m_a . r_b (one batched matrix product over joints for all pairs), and the epipolar line of
    x_a in camera c is a fixed linear map of (r_a, m_a) (both in ``rig_constants``). Rows are done in blocks
    of about `max_elements` (row, column, joint) entries (at least 16 rows: fewer calls on large rigs), which
    bounds the memory and keeps them in the cache. Against the former per-view blocks: 4 cameras / 1 person
    0.35 -> 0.14 ms, 16 / 6 2.8 -> 1.6 ms, but 64 / 12 60 -> 80 ms (all pairs, where those did half)."""
    D, J = mask.shape
    constants = rig_constants(rig)
    plucker = np.einsum("dja,dba->jdb", x, constants.plucker_maps[cams])  # (J, D, 6)
    dual = np.ascontiguousarray(np.concatenate([plucker[..., 3:], plucker[..., :3]], axis=-1).transpose(0, 2, 1))
    lines = plucker.reshape(J * D, 6).dot(constants.line_maps.T).reshape(J, D, len(rig), 2)  # 2-D: BLAS
    half_inv = 0.5 / np.maximum(np.sqrt(lines[..., 0] ** 2 + lines[..., 1] ** 2), 1e-12)  # (J, D, C)
    # half[a, b] = sum over joints of |x_b^T E x_a| / (2 |line of a in b's view|); the numerator is symmetric,
    # so a block of rows against the columns from its first row on also gives the transposed block: only
    # the upper triangle is computed, in blocks small enough to stay in the cache.
    half = np.empty((D, D))
    rows = max(16, max_elements // max(D * J, 1))
    for r in range(0, D, rows):
        a, b = slice(r, r + rows), slice(r, D)
        numerator = np.abs(np.matmul(plucker[:, a], dual[:, :, b]))  # (J, R, D - r)
        half[b, a] = np.sum(numerator * half_inv[:, b][:, :, cams[a]].transpose(0, 2, 1), axis=0).T
        half[a, b] = np.sum(numerator * half_inv[:, a][:, :, cams[b]], axis=0)
    cost = half + half.T  # exactly symmetric
    count = mask.astype(np.float64).dot(mask.T.astype(np.float64))
    comparable = (count >= min_common) & (cams[:, None] != cams[None, :])
    return np.where(comparable, cost / np.maximum(count, 1), np.nan)


def associate(rig: CameraRig, views: Sequence[int], persons: Sequence, gate: float = 0.05, min_conf: float = 0.3,
              min_views: int = 2, min_common: int = 3, refine: bool = True) -> np.ndarray:
    """Groups of detections of the same person across the views of one frame set.

    views[v] is the rig index of view v and persons[v] its detections (``Persons2D``, or anything with
    ``joints`` (P, J, 2) distorted pixels and ``conf`` (P, J)). `gate` is the largest accepted cost
    (normalised units, ~ pixels / focal length), `min_conf` the confidence a joint needs, `min_views` the
    fewest views a group needs, `min_common` the fewest shared confident joints that make two detections
    comparable. With `refine`, a second pass re-matches each view against the hypotheses built from all the
    other views, which undoes early mistakes of the greedy pass (two-view ambiguities along epipolar lines),
    and fragments of one person left in disjoint views are merged when their mean cost is within the gate.

    Returns groups (H, V) int64: per group the person index in each view, -1 where not seen; sorted."""
    if len(views) != len(persons):
        raise ValueError(f"associate: {len(views)} views but {len(persons)} detection sets")
    if len(set(views)) != len(views) or not all(0 <= int(c) < len(rig) for c in views):
        raise ValueError(f"associate: views must be distinct rig indices in [0, {len(rig)}), got {list(views)}")
    x, mask, view_of, det_of = _stack_detections(rig, views, persons, min_conf)
    if not len(x):
        return np.zeros((0, len(views)), dtype=np.int64)
    bounds = np.searchsorted(view_of, np.arange(len(views) + 1))  # view v's detections: bounds[v]:bounds[v+1]
    cams = np.asarray(views, dtype=np.int64)[view_of]
    pair = epipolar_costs(rig, cams, x * mask[..., None], mask, min_common)
    comparable = np.isfinite(pair).astype(np.float64)
    pair = np.where(comparable > 0, pair, 0.0)
    member = np.full(len(x), -1)  # hypothesis id of each detection
    for v in list(range(len(views))) * (2 if refine else 1):
        rows = slice(bounds[v], bounds[v + 1])  # the view's detections are contiguous
        member[rows] = -1
        hyp_ids = np.flatnonzero(np.bincount(member[member >= 0]))  # sorted, as np.unique, without a sort
        if bounds[v + 1] > bounds[v] and len(hyp_ids):
            onehot = (member[None, :] == hyp_ids[:, None]).astype(np.float64)  # (H, D)
            cost = _mean_cost(onehot, pair[:, rows], comparable[:, rows])  # (H, B)
            allowed = cost <= gate
            h_idx, b_idx = linear_sum_assignment(np.where(allowed, cost, 1e6))
            keep = allowed[h_idx, b_idx]
            member[bounds[v] + b_idx[keep]] = hyp_ids[h_idx[keep]]
        fresh = np.flatnonzero(member[rows] < 0) + bounds[v]
        member[fresh] = member.max() + 1 + np.arange(len(fresh))
    if refine:
        member = _merge_fragments(member, view_of, len(views), pair, comparable, gate)
    ids, inverse = np.unique(member, return_inverse=True)
    groups = np.full((len(ids), len(views)), -1, dtype=np.int64)
    groups[inverse, view_of] = det_of
    groups = groups[(groups >= 0).sum(axis=1) >= min_views]
    return groups[np.lexsort(np.where(groups >= 0, groups, np.iinfo(np.int64).max).T[::-1])]


def _stack_detections(rig: CameraRig, views: Sequence[int], persons: Sequence, min_conf: float):
    """All views' detections stacked: homogeneous normalised joints x (D, J, 3), confident-joint mask (D, J),
    and each detection's view and index in that view (D,)."""
    joints, conf = [], []
    for v, det in enumerate(persons):
        j, k = np.asarray(det.joints, dtype=np.float64), np.asarray(det.conf, dtype=np.float64)
        if j.ndim != 3 or j.shape[2] != 2 or k.shape != j.shape[:2]:
            raise ValueError(f"associate: view {v}: expected joints (P, J, 2) and conf (P, J), "
                             f"got {j.shape} and {k.shape}")
        joints.append(j)
        conf.append(k)
    if len({j.shape[1] for j in joints}) > 1:
        raise ValueError(f"associate: all views need the same joints, got {[j.shape[1] for j in joints]}")
    counts = [len(j) for j in joints]
    view_of = np.repeat(np.arange(len(views)), counts).astype(np.int64)
    det_of = np.concatenate([np.arange(n) for n in counts] + [np.zeros(0)]).astype(np.int64)
    J = joints[0].shape[1] if joints else 0
    j = np.concatenate(joints + [np.zeros((0, J, 2))])
    mask = (np.concatenate(conf + [np.zeros((0, J))]) > min_conf) & np.isfinite(j).all(-1)
    cam = np.asarray(views, dtype=np.int64)[view_of]
    xn = undistort_points(np.where(mask[..., None], j, 0.0), rig.K[cam, None], rig.dist[cam, None])
    return np.concatenate([xn, np.ones(xn.shape[:-1] + (1,))], axis=-1), mask, view_of, det_of


def _mean_cost(left: np.ndarray, pair: np.ndarray, comparable: np.ndarray) -> np.ndarray:
    """Mean of the comparable pair costs between the members of groups, left (H, A) one-hot rows, and each
    column of pair and comparable (A, B) (float 0/1). Inf where none."""
    total, count = left.dot(pair), left.dot(comparable)
    return np.where(count > 0, total / np.maximum(count, 1.0), np.inf)


def _merge_fragments(member: np.ndarray, view_of: np.ndarray, num_views: int, pair: np.ndarray,
                     comparable: np.ndarray, gate: float) -> np.ndarray:
    """Merge, cheapest first, hypotheses in disjoint views whose mean pair cost is within the gate: the
    re-matching pass can leave one person as two self-consistent fragments. The groups' cost sums are
    formed once and updated per merge (O(H^2), not a pass over all detection pairs)."""
    member = member.copy()
    ids, inverse = np.unique(member, return_inverse=True)
    onehot = (inverse[None, :] == np.arange(len(ids))[:, None]).astype(np.float64)  # (H, D)
    total, count = onehot.dot(pair).dot(onehot.T), onehot.dot(comparable).dot(onehot.T)  # (H, H)
    seen_in = onehot.dot(np.eye(num_views)[view_of]) > 0  # (H, V)
    alive = np.ones(len(ids), dtype=bool)
    while True:
        cost = np.where(count > 0, total / np.maximum(count, 1.0), np.inf)
        seen = seen_in.astype(np.float64)
        cost[(seen.dot(seen.T) > 0) | ~alive[:, None] | ~alive[None, :]] = np.inf  # same view, diagonal, merged
        a, b = np.unravel_index(np.argmin(cost), cost.shape)
        if not cost[a, b] <= gate:
            return member
        for sums in (total, count):  # the merged group's sums: rows, then columns, of a and b added
            sums[a] += sums[b]
            sums[:, a] += sums[:, b]
        seen_in[a] |= seen_in[b]
        alive[b] = False
        member[member == ids[b]] = ids[a]


def gather(groups: np.ndarray, views: Sequence[int], persons: Sequence, cameras: int):
    """Stack the detections of associated persons for ``triangulate``.

    groups (H, V) from ``associate``; views the rig index of each view; persons[v] the detections of view v
    (``joints``, ``conf``, ``cov``). Returns joints (H, J, C, 2), conf (H, J, C), cov (H, J, C, 3) over the
    C rig cameras, conf 0 where a camera has no detection of the person."""
    J = next((np.shape(p.conf)[1] for p in persons), 0)
    joints = np.zeros((len(groups), J, cameras, 2))
    conf = np.zeros((len(groups), J, cameras))
    cov = np.zeros((len(groups), J, cameras, 3))
    for v, (camera, det) in enumerate(zip(views, persons)):
        seen = groups[:, v] >= 0
        index = groups[seen, v]
        joints[seen, :, camera] = det.joints[index]
        conf[seen, :, camera] = det.conf[index]
        cov[seen, :, camera] = det.cov[index]
    return joints, conf, cov
