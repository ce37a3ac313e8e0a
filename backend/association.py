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
from edgepose.proto.camera import CameraRig
from scipy.optimize import linear_sum_assignment


def epipolar_costs(E: np.ndarray, xa: np.ndarray, ca: np.ndarray, xb: np.ndarray, cb: np.ndarray,
                   min_common: int = 3) -> np.ndarray:
    """Pairwise costs (A, B) between detections a (any views) and b (one view), NaN where not comparable.

    E (C, C, 3, 3) essential matrices (``CameraRig.essential_matrices``); xa (A, J, 3), xb (B, J, 3)
    homogeneous normalised joints; ca (A, J), cb (B, J) masks of confident joints. Cost = mean over joints
    confident in both of (d(x_b, E_ab x_a) + d(x_a, E_ab^T x_b)) / 2, d the point-to-line distance."""
    lines_b = np.einsum("aij,anj->ani", E, xa)  # (A, J, 3): epipolar lines of xa in view b
    lines_a = np.einsum("aji,bnj->abni", E, xb)  # (A, B, J, 3): epipolar lines of xb in each a's view
    d_b = np.abs(np.einsum("ani,bni->abn", lines_b, xb)) / np.maximum(
        np.linalg.norm(lines_b[..., :2], axis=-1), 1e-12)[:, None, :]
    d_a = np.abs(np.einsum("abni,ani->abn", lines_a, xa)) / np.maximum(
        np.linalg.norm(lines_a[..., :2], axis=-1), 1e-12)
    both = ca[:, None, :] & cb[None, :, :]
    count = both.sum(-1)
    total = np.where(both, 0.5 * (d_a + d_b), 0.0).sum(-1)
    return np.where(count >= min_common, total / np.maximum(count, 1), np.nan)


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
    E = rig.essential_matrices()
    xs, masks = [], []
    for v, (c, det) in enumerate(zip(views, persons)):
        j, k = np.asarray(det.joints, dtype=np.float64), np.asarray(det.conf, dtype=np.float64)
        if j.ndim != 3 or j.shape[2] != 2 or k.shape != j.shape[:2]:
            raise ValueError(f"associate: view {v}: expected joints (P, J, 2) and conf (P, J), "
                             f"got {j.shape} and {k.shape}")
        ok = (k > min_conf) & np.isfinite(j).all(-1)
        xn = rig[int(c)].undistort_points(np.where(ok[..., None], j, 0.0))
        xs.append(np.concatenate([xn, np.ones(xn.shape[:-1] + (1,))], axis=-1))
        masks.append(ok)
    counts = [len(x) for x in xs]
    view_of = np.repeat(np.arange(len(views)), counts).astype(np.int64)
    det_of = np.concatenate([np.arange(n) for n in counts] + [np.zeros(0, dtype=np.int64)]).astype(np.int64)
    if not view_of.size:
        return np.zeros((0, len(views)), dtype=np.int64)
    x, mask = np.concatenate(xs), np.concatenate(masks)
    cam = np.asarray(views, dtype=np.int64)[view_of]
    # Pairwise costs of all detections, one view (column block) at a time; NaN within a view.
    pair = np.empty((len(x), len(x)))
    for v in range(len(views)):
        rows = view_of == v
        pair[:, rows] = epipolar_costs(E[cam, views[v]], x, mask, x[rows], mask[rows], min_common)
    pair[view_of[:, None] == view_of[None, :]] = np.nan
    comparable = np.isfinite(pair)
    pair = np.where(comparable, pair, 0.0)
    member = np.full(len(x), -1)  # hypothesis id of each detection
    passes = list(range(len(views))) * (2 if refine else 1)
    for v in passes:
        rows = np.flatnonzero(view_of == v)
        member[rows] = -1
        seen = np.flatnonzero(member >= 0)
        if len(rows) and len(seen):
            hyp_ids, inverse = np.unique(member[seen], return_inverse=True)
            onehot = (inverse[None, :] == np.arange(len(hyp_ids))[:, None]).astype(np.float64)
            cost = _mean_cost(onehot, pair[np.ix_(seen, rows)], comparable[np.ix_(seen, rows)])  # (H, B)
            allowed = cost <= gate
            h_idx, b_idx = linear_sum_assignment(np.where(allowed, cost, 1e6))
            keep = allowed[h_idx, b_idx]
            member[rows[b_idx[keep]]] = hyp_ids[h_idx[keep]]
        fresh = rows[member[rows] < 0]
        member[fresh] = member.max() + 1 + np.arange(len(fresh))
    if refine:
        member = _merge_fragments(member, view_of, len(views), pair, comparable, gate)
    ids, inverse = np.unique(member, return_inverse=True)
    groups = np.full((len(ids), len(views)), -1, dtype=np.int64)
    groups[inverse, view_of] = det_of
    groups = groups[(groups >= 0).sum(axis=1) >= min_views]
    order = np.lexsort(np.where(groups >= 0, groups, np.iinfo(np.int64).max).T[::-1])
    return groups[order]


def _mean_cost(left: np.ndarray, pair: np.ndarray, comparable: np.ndarray, right=None) -> np.ndarray:
    """Mean of the comparable pair costs between the members of groups: left (H, A) one-hot rows, pair and
    comparable (A, B), right (K, B) one-hot rows (None: each column its own group). Inf where none."""
    total, count = left.dot(pair), left.dot(comparable.astype(np.float64))
    if right is not None:
        total, count = total.dot(right.T), count.dot(right.T)
    return np.where(count > 0, total / np.maximum(count, 1.0), np.inf)


def _merge_fragments(member: np.ndarray, view_of: np.ndarray, num_views: int, pair: np.ndarray,
                     comparable: np.ndarray, gate: float) -> np.ndarray:
    """Merge, cheapest first, hypotheses in disjoint views whose mean pair cost is within the gate: the
    re-matching pass can leave one person as two self-consistent fragments."""
    member = member.copy()
    while True:
        ids = np.unique(member)
        onehot = (member[None, :] == ids[:, None]).astype(np.float64)  # (H, D)
        seen_in = onehot.dot(np.eye(num_views)[view_of])  # (H, V) detections per view
        cost = _mean_cost(onehot, pair, comparable, onehot)
        cost[seen_in.dot(seen_in.T) > 0] = np.inf  # same view (and the diagonal): cannot be one person
        a, b = np.unravel_index(np.argmin(cost), cost.shape)
        if not cost[a, b] <= gate:
            return member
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
