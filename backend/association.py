"""Cross-view association of 2D person detections (Tanke et al., iterative greedy matching; DESIGN.md 5).

Hypotheses are seeded with the first view's detections. Each next view is matched against all hypotheses
at once: the cost of (hypothesis, detection) is the mean, over the hypothesis' member detections that share
at least `min_common` confident joints with the detection, of the mean symmetric point-to-epipolar-line
distance over those joints, in normalised image coordinates. Pairs above `gate` are vetoed, the Hungarian
method picks the assignment, and unmatched detections start new hypotheses. An optional second
pass re-matches each view against the hypotheses of all other views and merges fragments. Hypotheses seen in
at least `min_views` views are the output. All pairwise costs are computed once, for all views together.

The whole of it runs compiled (``jit.kernel``, one call per frame set): at these sizes numpy's per-call cost
made up most of the former batched formulation (it was checked against it when replaced: the same groups on
200 random scenes like those of tests/test_backend_association.py).
``edgepose bench backend --json``, association median, lowest of 3 runs (64 / 12: 2), the former and this
alternating, load 0.9-1.7: 4 cameras / 1 person 1.18 -> 0.09 ms, 16 / 6 5.7 -> 0.76 ms, 64 / 12 111 -> 31 ms
(there the pair costs, D^2 / 2 x 17 line-point products, are 3/4 of it).
"""
import math
from typing import Sequence

import numpy as np
from edgepose.proto.camera import CameraRig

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
def _half_inverse_norms(E, xt, first: int, stop: int, out) -> None:
    """out[j, i] = 1 / (2 |first two coefficients of the epipolar line E x|) (at most 5e11) of joint j of
    detection first + i, xt (3, J, D) the joints' homogeneous coordinates."""
    for j in range(xt.shape[1]):
        for i in range(stop - first):
            x0, x1, x2 = xt[0, j, first + i], xt[1, j, first + i], xt[2, j, first + i]
            l0, l1 = E[0, 0] * x0 + E[0, 1] * x1 + E[0, 2] * x2, E[1, 0] * x0 + E[1, 1] * x1 + E[1, 2] * x2
            out[j, i] = 0.5 / max(math.sqrt(l0 * l0 + l1 * l1), 1e-12)


@kernel
def _pair_costs(x, mask, cams, E, min_common: int):
    """``epipolar_costs`` (D, D); detections of one camera in runs of consecutive indices (any order of
    runs). The numerator x_b^T E x_a is the same for both distances of a pair, so each pair costs one
    line-point product per joint, times the sum of the two lines' inverse norms (those of the second run's
    detections formed once per pair of runs). Joints outermost, the second run's detections innermost:
    that loop vectorises when long enough (16 and more, as LLVM unrolls it)."""
    D, J = mask.shape
    cost = np.full((D, D), np.nan)
    starts = np.zeros(D + 1, dtype=np.int64)  # the runs: starts[r]:starts[r + 1], r < runs
    runs, longest = 0, 0
    for d in range(1, D + 1):
        if d == D or cams[d] != cams[d - 1]:
            runs += 1
            starts[runs] = d
            longest = max(longest, d - starts[runs - 1])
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
            Eab = E[ca, cb]
            _half_inverse_norms(Eab.T, xt, b0, b1, inv_b)  # of the lines of b in a's camera
            nb = b1 - b0
            for a in range(a0, a1):
                total[:nb] = 0.0
                count[:nb] = 0.0
                for j in range(J):
                    x0, x1, x2 = xt[0, j, a], xt[1, j, a], xt[2, j, a]
                    l0 = Eab[0, 0] * x0 + Eab[0, 1] * x1 + Eab[0, 2] * x2  # the line of a in b's camera
                    l1 = Eab[1, 0] * x0 + Eab[1, 1] * x1 + Eab[1, 2] * x2
                    l2 = Eab[2, 0] * x0 + Eab[2, 1] * x1 + Eab[2, 2] * x2
                    inv_a, wa = 0.5 / max(math.sqrt(l0 * l0 + l1 * l1), 1e-12), weight[j, a]
                    for i in range(nb):
                        b = b0 + i
                        total[i] += abs(l0 * xt[0, j, b] + l1 * xt[1, j, b] + l2 * xt[2, j, b]) * (inv_a + inv_b[j, i])
                        count[i] += wa * weight[j, b]
                for i in range(nb):
                    if count[i] >= min_common:
                        cost[a, b0 + i] = cost[b0 + i, a] = total[i] / max(count[i], 1.0)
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
    joints, conf, counts = _stack_detections(persons)
    if not len(joints):
        return np.zeros((0, len(views)), dtype=np.int64)
    return _associate(joints, conf, counts, np.asarray(views, dtype=np.int64), rig.K, rig.dist,
                      rig_constants(rig).essential, float(min_conf), int(min_common), float(gate), bool(refine),
                      int(min_views))


def _stack_detections(persons: Sequence):
    """All views' detections stacked: joints (D, J, 2), conf (D, J), and how many each view has (V,)."""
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
    J = joints[0].shape[1] if joints else 0
    return (np.concatenate(joints + [np.zeros((0, J, 2))]), np.concatenate(conf + [np.zeros((0, J))]),
            np.array([len(j) for j in joints], dtype=np.int64))


@kernel
def _associate(joints, conf, counts, views, K, dist, E, min_conf: float, min_common: int, gate: float,
               refine: bool, min_views: int):
    """``associate`` on all views' detections stacked, joints (D, J, 2) and conf (D, J), counts[v] of them
    from view v (rig camera views[v]): the groups (H, V)."""
    V, D = len(views), len(joints)
    view_of, det_of, cams = np.empty(D, dtype=np.int64), np.empty(D, dtype=np.int64), np.empty(D, dtype=np.int64)
    bounds = np.zeros(V + 1, dtype=np.int64)  # view v's detections: bounds[v]:bounds[v + 1]
    for v in range(V):
        bounds[v + 1] = bounds[v] + counts[v]
        for i in range(counts[v]):
            view_of[bounds[v] + i], det_of[bounds[v] + i], cams[bounds[v] + i] = v, i, views[v]
    x, mask = _normalised_detections(joints, conf, cams, K, dist, min_conf)
    pair = _pair_costs(x, mask, cams, E, min_common)
    member = np.full(D, -1)  # hypothesis id of each detection
    for step in range(V * (2 if refine else 1)):
        lo, hi = bounds[step % V], bounds[step % V + 1]
        hyp_ids, cost = _hypothesis_costs(member, pair, lo, hi)
        H, B = cost.shape
        if H and B:
            # vetoed pairs cost 1e6; the rows of the assignment are the shorter side
            vetoed = np.empty((H, B) if H <= B else (B, H))
            for h in range(H):
                for b in range(B):
                    value = cost[h, b] if cost[h, b] <= gate else 1e6
                    if H <= B:
                        vetoed[h, b] = value
                    else:
                        vetoed[b, h] = value
            chosen = _assignment(vetoed)
            for i in range(len(chosen)):
                h, b = (i, chosen[i]) if H <= B else (chosen[i], i)
                if cost[h, b] <= gate:
                    member[lo + b] = hyp_ids[h]
        fresh = member.max() + 1  # unmatched detections start new hypotheses
        for d in range(lo, hi):
            if member[d] < 0:
                member[d] = fresh
                fresh += 1
    if refine:
        _merge_fragments(member, view_of, V, pair, gate)
    return _groups(member, view_of, det_of, V, min_views)


@kernel
def _assignment(cost):
    """The minimum-cost assignment of the rows of cost (R, K), R <= K, to distinct columns: each row's column.

    Shortest augmenting paths with dual potentials (Jonker-Volgenant as in Crouse 2016, the algorithm of
    scipy's linear_sum_assignment, whose optimum it finds), written here because ``associate`` runs it once
    per view in each of two passes: scipy's, called from Python between kernels, made that 2 V scipy and
    kernel calls per frame set, association at 4 cameras / 1 person 0.23 ms against 0.08 ms with the whole
    loop compiled (``edgepose bench backend``; 16 / 6 1.5 -> 0.8 ms)."""
    R, K = cost.shape
    u, v = np.zeros(R), np.zeros(K)
    col_of_row, row_of_col, path = np.full(R, -1), np.full(K, -1), np.full(K, -1)
    shortest = np.empty(K)
    row_seen, col_seen = np.zeros(R, dtype=np.bool_), np.zeros(K, dtype=np.bool_)
    for start in range(R):
        shortest[:] = np.inf
        row_seen[:] = False
        col_seen[:] = False
        i, low, sink = start, 0.0, -1
        while sink < 0:  # Dijkstra over the reduced costs until a free column is reached
            row_seen[i] = True
            best, nearest = np.inf, -1
            for j in range(K):
                if col_seen[j]:
                    continue
                reduced = low + cost[i, j] - u[i] - v[j]
                if reduced < shortest[j]:
                    shortest[j], path[j] = reduced, i
                if shortest[j] < best or (shortest[j] == best and row_of_col[j] < 0):
                    best, nearest = shortest[j], j
            low = best
            col_seen[nearest] = True
            if row_of_col[nearest] < 0:
                sink = nearest
            else:
                i = row_of_col[nearest]
        u[start] += low
        for i in range(R):
            if row_seen[i] and i != start:
                u[i] += low - shortest[col_of_row[i]]
        for j in range(K):
            if col_seen[j]:
                v[j] -= low - shortest[j]
        j = sink
        while True:  # augment along the path
            i = path[j]
            row_of_col[j] = i
            col_of_row[i], j = j, col_of_row[i]
            if i == start:
                break
    return col_of_row


@kernel
def _hypothesis_costs(member, pair, lo: int, hi: int):
    """Clear the hypotheses of detections lo:hi (one view) in member (D,), then return the ids of the
    hypotheses left (H,), ascending, and the cost (H, hi - lo) of each against each of those detections:
    the mean of the comparable (finite) pair costs over the hypothesis' members, inf where none."""
    for d in range(lo, hi):
        member[d] = -1
    hyp_ids, index = _dense_ids(member)
    total = np.zeros((len(hyp_ids), hi - lo))
    count = np.zeros((len(hyp_ids), hi - lo))
    for d in range(len(member)):
        if member[d] >= 0:
            h = index[d]
            for b in range(hi - lo):
                value = pair[d, lo + b]
                if math.isfinite(value):
                    total[h, b] += value
                    count[h, b] += 1.0
    cost = np.empty(total.shape)
    for h in range(len(hyp_ids)):
        for b in range(hi - lo):
            cost[h, b] = total[h, b] / count[h, b] if count[h, b] > 0 else np.inf
    return hyp_ids, cost


@kernel
def _dense_ids(member):
    """The distinct hypothesis ids >= 0 in member, ascending (H,), and each detection's position among them
    (D,) (-1 for -1): hypothesis ids are small, so a table over them replaces a sort."""
    top = -1
    for d in range(len(member)):
        top = max(top, member[d])
    slot = np.full(top + 1, -1)
    for d in range(len(member)):
        if member[d] >= 0:
            slot[member[d]] = 0
    H = 0
    for i in range(top + 1):
        if slot[i] == 0:
            slot[i] = H
            H += 1
    ids, index = np.empty(H, dtype=np.int64), np.full(len(member), -1)
    for i in range(top + 1):
        if slot[i] >= 0:
            ids[slot[i]] = i
    for d in range(len(member)):
        if member[d] >= 0:
            index[d] = slot[member[d]]
    return ids, index


@kernel
def _merge_fragments(member, view_of, num_views: int, pair, gate: float) -> None:
    """Merge in member, cheapest first, hypotheses in disjoint views whose mean pair cost is within the gate:
    the re-matching pass can leave one person as two self-consistent fragments. The groups' cost sums are
    formed once and updated per merge (O(H^2) per merge, not a pass over all detection pairs)."""
    D = len(member)
    ids, index = _dense_ids(member)
    H = len(ids)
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
    ids, index = _dense_ids(member)
    groups = np.full((len(ids), num_views), -1)
    for d in range(len(member)):
        groups[index[d], view_of[d]] = det_of[d]
    order = np.empty(len(ids), dtype=np.int64)  # the groups kept, then sorted by insertion (they are few)
    kept = 0
    for h in range(len(ids)):
        seen = 0
        for v in range(num_views):
            seen += groups[h, v] >= 0
        if seen >= min_views:
            k = kept
            while k > 0 and _row_less(groups[h], groups[order[k - 1]]):
                order[k] = order[k - 1]
                k -= 1
            order[k] = h
            kept += 1
    out = np.empty((kept, num_views), dtype=np.int64)
    for i in range(kept):
        for v in range(num_views):
            out[i, v] = groups[order[i], v]
    return out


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
    groups, views = np.ascontiguousarray(groups, dtype=np.int64), np.asarray(views, dtype=np.int64)
    if groups.ndim != 2 or groups.shape[1] != len(views) or len(persons) != len(views):
        raise ValueError(f"gather: expected groups (H, {len(views)}) and {len(views)} detection sets, got groups "
                         f"{groups.shape} and {len(persons)} sets")
    if len(views) and (views.min() < 0 or views.max() >= cameras or np.any(groups >= counts)):
        raise ValueError(f"gather: views must be camera indices in [0, {cameras}) and groups index each view's "
                         f"detections (counts {counts.tolist()}), got views {views.tolist()}")
    # float64 throughout: the empty float64 block sets the concatenation's type
    joints = np.concatenate([p.joints for p in persons] + [np.zeros((0, J, 2))])
    conf = np.concatenate([p.conf for p in persons] + [np.zeros((0, J))])
    cov = np.concatenate([p.cov for p in persons] + [np.zeros((0, J, 3))])
    return _gather(groups, views, counts, joints, conf, cov, int(cameras))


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
