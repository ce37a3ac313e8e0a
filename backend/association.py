"""Cross-view association of 2D person detections (Tanke et al., iterative greedy matching; DESIGN.md 5).

Hypotheses are seeded with the first view's detections. Each next view is matched against all hypotheses
at once: the cost of (hypothesis, detection) is the mean, over the hypothesis' member detections that share
at least `min_common` confident joints with the detection, of the mean symmetric point-to-epipolar-line
distance over those joints, in normalised image coordinates. Pairs above `gate` are vetoed, the Hungarian
method (scipy) picks the assignment, and unmatched detections start new hypotheses. An optional second
pass re-matches each view against the hypotheses of all other views and merges fragments. Hypotheses seen in
at least `min_views` views are the output. All pairwise costs are computed once, one view block at a time.
"""
from typing import Sequence

import numpy as np
from edgepose.proto.camera import CameraRig, undistort_points
from scipy.optimize import linear_sum_assignment


def epipolar_costs(E: np.ndarray, cams_a: np.ndarray, counts_a: np.ndarray, xa: np.ndarray, ca: np.ndarray,
                   xb: np.ndarray, cb: np.ndarray, min_common: int = 3) -> np.ndarray:
    """Pairwise costs (A, B) between detections a (any views) and b (one view), NaN where not comparable.

    E (C, 3, 3): E[c] the essential matrix from camera c to b's camera (``CameraRig.essential_matrices()[:,
    cam_b]``); the a's come in runs of one camera each: counts_a[k] detections of camera cams_a[k];
    xa (A, J, 3), xb (B, J, 3) homogeneous normalised joints, zero vectors where not confident;
    ca (A, J), cb (B, J) masks of confident joints. Cost = mean over joints confident in both of
    (d(x_b, E x_a) + d(x_a, E^T x_b)) / 2, d the point-to-line distance. Both distances share the numerator
    |x_b^T E x_a|, zero where a joint is not confident, computed by one batched matrix product over joints;
    the work runs on (J, A, B) arrays in place."""
    lines_b = np.matmul(xa, np.repeat(E[cams_a], counts_a, axis=0).transpose(0, 2, 1))  # (A, J, 3)
    weight = 0.5 / np.maximum(np.hypot(np.matmul(xb[None], E[cams_a, None, :, :1]),
                                       np.matmul(xb[None], E[cams_a, None, :, 1:2]))[..., 0], 1e-12)  # (K, B, J)
    weight = np.repeat(weight.transpose(2, 0, 1), counts_a, axis=1)  # (J, A, B): 1 / 2|line of b in a's view|
    weight += (0.5 / np.maximum(np.hypot(lines_b[..., 0], lines_b[..., 1]), 1e-12)).T[:, :, None]
    weight *= np.abs(np.matmul(lines_b.transpose(1, 0, 2), xb.transpose(1, 2, 0)))
    count = ca.astype(np.float64).dot(cb.T.astype(np.float64))
    return np.where(count >= min_common, weight.sum(axis=0) / np.maximum(count, 1), np.nan)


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
    pair = _pair_costs(rig, views, x, mask, bounds, min_common)
    comparable = np.isfinite(pair).astype(np.float64)
    pair = np.where(comparable > 0, pair, 0.0)
    member = np.full(len(x), -1)  # hypothesis id of each detection
    for v in list(range(len(views))) * (2 if refine else 1):
        rows = slice(bounds[v], bounds[v + 1])  # the view's detections are contiguous
        member[rows] = -1
        hyp_ids = np.unique(member[member >= 0])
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


def _pair_costs(rig: CameraRig, views: Sequence[int], x: np.ndarray, mask: np.ndarray, bounds: np.ndarray,
                min_common: int) -> np.ndarray:
    """Symmetric (D, D) epipolar costs of all detections (view v's are rows bounds[v]:bounds[v+1]), NaN
    within a view or where not comparable; one view's block against the earlier views at a time."""
    E = rig.essential_matrices()
    cams, counts = np.asarray(views, dtype=np.int64), np.diff(bounds)
    x = x * mask[..., None]
    pair = np.full((len(x), len(x)), np.nan)
    for v in range(1, len(views)):
        prev, rows = slice(0, bounds[v]), slice(bounds[v], bounds[v + 1])
        block = epipolar_costs(E[:, views[v]], cams[:v], counts[:v], x[prev], mask[prev], x[rows], mask[rows],
                               min_common)
        pair[prev, rows] = block
        pair[rows, prev] = block.T
    return pair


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
