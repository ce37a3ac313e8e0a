"""Cross-view association of 2D person detections (Tanke et al., iterative greedy matching; DESIGN.md 5).

Hypotheses are seeded with the first view's detections. Each next view is matched against all hypotheses
at once: the cost of (hypothesis, detection) is the mean, over the hypothesis' member detections that share
at least `min_common` confident joints with the detection, of the mean symmetric point-to-epipolar-line
distance over those joints, in normalised image coordinates. Pairs above `gate` are vetoed, the Hungarian
method (scipy) picks the assignment, and unmatched detections start new hypotheses. An optional second
pass re-matches each view against the hypotheses of all other views and merges fragments. Hypotheses seen in
at least `min_views` views are the output. All pairwise costs are computed once, for all views together.

The loops are compiled (``jit.kernel``): at these sizes numpy's per-call cost made up most of the former
batched formulation; scipy's Hungarian method stays, called once per view (~2 us a call).
``edgepose bench backend --json``, association median, lowest of 2-3 runs, load 2-4: 4 cameras / 1 person
1.14 -> 0.31 ms, 16 / 6 6.4 -> 1.28 ms, 64 / 12 126 -> 33 ms.
"""
import math
from typing import Sequence

import numpy as np
from edgepose.proto.camera import CameraRig
from scipy.optimize import linear_sum_assignment

from .camera_kernels import undistort
from .jit import kernel
from .rig_constants import rig_constants


@kernel
def _normalised_detections(joints, conf, cams, K, dist, min_conf: float):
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
def _half_lines(x, first: int, stop: int, E, transpose: bool, out) -> None:
    """out[i, :, j] = the epipolar line E x_j (E^T x_j with `transpose`) of joint j of detection first + i,
    scaled to half over the norm of its first two coefficients (zero for a zero vector)."""
    J = x.shape[1]
    for i in range(stop - first):
        for j in range(J):
            p = x[first + i, j]
            l0, l1, l2 = 0.0, 0.0, 0.0
            for e in range(3):
                a = E[e, 0] if transpose else E[0, e]
                b = E[e, 1] if transpose else E[1, e]
                c = E[e, 2] if transpose else E[2, e]
                l0 += a * p[e]
                l1 += b * p[e]
                l2 += c * p[e]
            half_inv = 0.5 / max(np.sqrt(l0 * l0 + l1 * l1), 1e-12)
            out[i, 0, j], out[i, 1, j], out[i, 2, j] = l0 * half_inv, l1 * half_inv, l2 * half_inv


@kernel
def _pair_costs(x, mask, cams, E, min_common: int):
    """``epipolar_costs`` (D, D); detections of one camera in runs of consecutive indices (any order of
    runs): per pair of runs, the epipolar lines of each run's detections in the other's camera are formed
    once, then each pair of detections costs two line-point products per joint."""
    D, J = mask.shape
    cost = np.full((D, D), np.nan)
    starts = [0]
    for d in range(1, D):
        if cams[d] != cams[d - 1]:
            starts.append(d)
    starts.append(D)
    longest = 0
    for r in range(len(starts) - 1):
        longest = max(longest, starts[r + 1] - starts[r])
    xt = np.zeros((D, 3, J))  # joints last: the inner loops run over contiguous joints
    weight = np.zeros((D, J))
    for d in range(D):
        for j in range(J):
            weight[d, j] = 1.0 if mask[d, j] else 0.0
            for e in range(3):
                xt[d, e, j] = x[d, j, e]
    lines_a, lines_b = np.empty((longest, 3, J)), np.empty((longest, 3, J))
    for ra in range(len(starts) - 1):
        a0, a1 = starts[ra], starts[ra + 1]
        for rb in range(ra + 1, len(starts) - 1):
            b0, b1 = starts[rb], starts[rb + 1]
            ca, cb = cams[a0], cams[b0]
            if ca == cb:
                continue
            _half_lines(x, a0, a1, E[ca, cb], False, lines_a)  # lines of a in b's camera
            _half_lines(x, b0, b1, E[ca, cb], True, lines_b)   # and of b in a's
            for a in range(a0, a1):
                la = lines_a[a - a0]
                for b in range(b0, b1):
                    lb = lines_b[b - b0]
                    total, count = 0.0, 0.0
                    for j in range(J):
                        total += (abs(la[0, j] * xt[b, 0, j] + la[1, j] * xt[b, 1, j] + la[2, j] * xt[b, 2, j])
                                  + abs(lb[0, j] * xt[a, 0, j] + lb[1, j] * xt[a, 1, j] + lb[2, j] * xt[a, 2, j]))
                        count += weight[a, j] * weight[b, j]
                    if count >= min_common:
                        cost[a, b] = cost[b, a] = total / max(count, 1.0)
    return cost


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
    return _pair_costs(x, mask, cams, rig_constants(rig).essential, int(min_common))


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
    joints, conf, view_of, det_of = _stack_detections(persons)
    if not len(joints):
        return np.zeros((0, len(views)), dtype=np.int64)
    bounds = np.searchsorted(view_of, np.arange(len(views) + 1))  # view v's detections: bounds[v]:bounds[v+1]
    cams = np.asarray(views, dtype=np.int64)[view_of]
    x, mask = _normalised_detections(joints, conf, cams, rig.K, rig.dist, float(min_conf))
    pair = _pair_costs(x, mask, cams, rig_constants(rig).essential, int(min_common))
    member = np.full(len(x), -1)  # hypothesis id of each detection
    gate = float(gate)
    for v in list(range(len(views))) * (2 if refine else 1):
        lo, hi = int(bounds[v]), int(bounds[v + 1])
        hyp_ids, cost = _hypothesis_costs(member, pair, lo, hi)
        if cost.size:
            h_idx, b_idx = linear_sum_assignment(np.where(cost <= gate, cost, 1e6))
        else:
            h_idx = b_idx = np.zeros(0, dtype=np.int64)
        _assign(member, hyp_ids, h_idx, b_idx, cost, gate, lo, hi)
    if refine:
        _merge_fragments(member, view_of, len(views), pair, gate)
    return _groups(member, view_of, det_of, len(views), int(min_views))


def _stack_detections(persons: Sequence):
    """All views' detections stacked: joints (D, J, 2) and conf (D, J), each detection's view and index in
    that view (D,)."""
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
    view_of = np.repeat(np.arange(len(persons)), counts).astype(np.int64)
    det_of = np.concatenate([np.arange(n) for n in counts] + [np.zeros(0)]).astype(np.int64)
    J = joints[0].shape[1] if joints else 0
    return np.concatenate(joints + [np.zeros((0, J, 2))]), np.concatenate(conf + [np.zeros((0, J))]), view_of, det_of


@kernel
def _hypothesis_costs(member, pair, lo: int, hi: int):
    """Clear the hypotheses of detections lo:hi (one view) in member (D,), then return the ids of the
    hypotheses left (H,), ascending, and the cost (H, hi - lo) of each against each of those detections:
    the mean of the comparable (finite) pair costs over the hypothesis' members, inf where none."""
    D = len(member)
    member[lo:hi] = -1
    top = member.max()
    index = np.full(top + 1, -1)
    for d in range(D):
        if member[d] >= 0:
            index[member[d]] = 0
    hyp_ids = np.flatnonzero(index >= 0)
    for h in range(len(hyp_ids)):
        index[hyp_ids[h]] = h
    total = np.zeros((len(hyp_ids), hi - lo))
    count = np.zeros((len(hyp_ids), hi - lo))
    for d in range(D):
        if member[d] >= 0:
            h = index[member[d]]
            for b in range(hi - lo):
                value = pair[d, lo + b]
                if math.isfinite(value):
                    total[h, b] += value
                    count[h, b] += 1.0
    cost = np.full(total.shape, np.inf)
    for h in range(len(hyp_ids)):
        for b in range(hi - lo):
            if count[h, b] > 0:
                cost[h, b] = total[h, b] / count[h, b]
    return hyp_ids, cost


@kernel
def _assign(member, hyp_ids, h_idx, b_idx, cost, gate: float, lo: int, hi: int) -> None:
    """Apply an assignment of hypotheses to detections lo:hi in member, keeping the pairs within the gate;
    the detections left unmatched start new hypotheses."""
    for i in range(len(h_idx)):
        if cost[h_idx[i], b_idx[i]] <= gate:
            member[lo + b_idx[i]] = hyp_ids[h_idx[i]]
    fresh = member.max() + 1
    for d in range(lo, hi):
        if member[d] < 0:
            member[d] = fresh
            fresh += 1


@kernel
def _merge_fragments(member, view_of, num_views: int, pair, gate: float) -> None:
    """Merge in member, cheapest first, hypotheses in disjoint views whose mean pair cost is within the gate:
    the re-matching pass can leave one person as two self-consistent fragments. The groups' cost sums are
    formed once and updated per merge (O(H^2) per merge, not a pass over all detection pairs)."""
    D = len(member)
    ids = np.unique(member)
    H = len(ids)
    index = np.searchsorted(ids, member)
    total, count = np.zeros((H, H)), np.zeros((H, H))
    for a in range(D):
        for b in range(D):
            if math.isfinite(pair[a, b]):
                total[index[a], index[b]] += pair[a, b]
                count[index[a], index[b]] += 1.0
    seen = np.zeros((H, num_views), dtype=np.bool_)
    for d in range(D):
        seen[index[d], view_of[d]] = True
    alive = np.ones(H, dtype=np.bool_)
    while True:
        best, a, b = np.inf, -1, -1
        for i in range(H):
            for k in range(H):
                if not (alive[i] and alive[k] and count[i, k] > 0):
                    continue
                shared = False
                for v in range(num_views):
                    shared = shared or (seen[i, v] and seen[k, v])
                cost = total[i, k] / count[i, k]
                if not shared and cost < best:
                    best, a, b = cost, i, k
        if not best <= gate:
            return
        for i in range(H):  # the merged group's sums: rows, then columns, of a and b added
            total[a, i] += total[b, i]
            count[a, i] += count[b, i]
        for i in range(H):
            total[i, a] += total[i, b]
            count[i, a] += count[i, b]
        for v in range(num_views):
            seen[a, v] = seen[a, v] or seen[b, v]
        alive[b] = False
        for d in range(D):
            if member[d] == ids[b]:
                member[d] = ids[a]


@kernel
def _groups(member, view_of, det_of, num_views: int, min_views: int):
    """Groups (H, V) of the hypotheses in member seen in at least min_views views: per group the detection
    index in each view, -1 where not seen; rows in lexicographic order (-1 after every index)."""
    ids = np.unique(member)
    index = np.searchsorted(ids, member)
    groups = np.full((len(ids), num_views), -1)
    for d in range(len(member)):
        groups[index[d], view_of[d]] = det_of[d]
    keep = np.zeros(len(ids), dtype=np.bool_)
    for h in range(len(ids)):
        keep[h] = np.sum(groups[h] >= 0) >= min_views
    groups = groups[keep]
    order = np.arange(len(groups))
    for i in range(1, len(order)):  # insertion sort of the few rows
        k = i
        while k > 0 and _row_less(groups[order[k]], groups[order[k - 1]]):
            order[k], order[k - 1] = order[k - 1], order[k]
            k -= 1
    return groups[order]


@kernel
def _row_less(a, b) -> bool:
    """Whether group row a sorts before row b lexicographically, -1 (not seen) after every index."""
    for i in range(len(a)):
        if a[i] != b[i]:
            return b[i] < 0 or 0 <= a[i] < b[i]
    return False


def gather(groups: np.ndarray, views: Sequence[int], persons: Sequence, cameras: int):
    """Stack the detections of associated persons for ``triangulate``.

    groups (H, V) from ``associate``; views the rig index of each view; persons[v] the detections of view v
    (``joints``, ``conf``, ``cov``). Returns joints (H, J, C, 2), conf (H, J, C), cov (H, J, C, 3) over the
    C rig cameras, conf 0 where a camera has no detection of the person."""
    J = next((np.shape(p.conf)[1] for p in persons), 0)
    counts = np.array([len(p.conf) for p in persons], dtype=np.int64)
    # float64 throughout: the empty float64 block sets the concatenation's type
    joints = np.concatenate([p.joints for p in persons] + [np.zeros((0, J, 2))])
    conf = np.concatenate([p.conf for p in persons] + [np.zeros((0, J))])
    cov = np.concatenate([p.cov for p in persons] + [np.zeros((0, J, 3))])
    return _gather(np.ascontiguousarray(groups, dtype=np.int64), np.asarray(views, dtype=np.int64), counts, joints,
                   conf, cov, int(cameras))


@kernel
def _gather(groups, views, counts, joints, conf, cov, cameras: int):
    """``gather`` from all views' detections stacked (D, J, ...), counts[v] of them from view v."""
    H, V = groups.shape
    starts = np.zeros(V, dtype=np.int64)
    for v in range(1, V):
        starts[v] = starts[v - 1] + counts[v - 1]
    J = conf.shape[1]
    out_joints, out_conf, out_cov = np.zeros((H, J, cameras, 2)), np.zeros((H, J, cameras)), np.zeros((H, J, cameras, 3))
    for h in range(H):
        for v in range(V):
            if groups[h, v] < 0:
                continue
            d, c = starts[v] + groups[h, v], views[v]
            for j in range(J):
                out_joints[h, j, c, 0], out_joints[h, j, c, 1] = joints[d, j, 0], joints[d, j, 1]
                out_conf[h, j, c] = conf[d, j]
                out_cov[h, j, c, 0], out_cov[h, j, c, 1], out_cov[h, j, c, 2] = cov[d, j, 0], cov[d, j, 1], cov[d, j, 2]
    return out_joints, out_conf, out_cov
