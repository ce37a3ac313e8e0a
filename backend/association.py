"""Cross-view association of 2D person detections (Tanke et al., iterative greedy matching).

Hypotheses are seeded with the first view's detections. Each next view is matched against all hypotheses
at once: the cost of (hypothesis, detection) is the mean, over the hypothesis' member detections that share
at least `min_common` confident joints with the detection, of the mean symmetric point-to-epipolar-line
distance over those joints, in normalised image coordinates. Pairs above `gate` are vetoed (and those
where one member's cost exceeds `member_gate`: an exact agreement with one member must not carry a
detection into a hypothesis the other members deny), the Hungarian
method picks the assignment, and unmatched detections start new hypotheses. An optional second
pass re-matches each view against the hypotheses of all other views (those already seen in three or more
views choose first, the rest after them) and merges fragments. Hypotheses seen in at least `min_views` views
are the output. All pairwise costs are computed once, for all views together (``epipolar``); each view's
matching is a compiled minimum-cost assignment (``assignment``).

Around that matching, for large sites, far views, occlusion and false detections (issues 12.4 and 16.1):
- Camera pairs are pruned by the calibration: only pairs whose frusta, cut to the depth range and to the
  volume persons can be in, overlap are compared (``overlap.camera_overlap``, once per rig).
- The tracks' predictions (`predicted`) claim detections first: each track is projected into the views
  that see it and takes, one to one per view, the detection nearest its projection (mean joint distance
  across the ray in metres, within `proposal_gate_m`); members whose epipolar cost to the rest of their
  track's group (its `claim_anchors` members nearest their projections) exceeds the gate are released
  again. Claimed detections are fixed; pair costs are formed only for pairs with an unclaimed detection,
  so a tracked crowd costs O(tracks x views x anchors) instead of O(detections^2).
- Two-view groups need support (`two_view_support`): a track claimed them or their two-view triangulation
  is near a track's prediction; or else they are plausible (joints within the depth range and volume,
  limbs within `bone_ratio_min`..`bone_ratio_max` x their prior, for `plausible_fraction` of them) and not an
  epipolar ghost (no view that should see the point has a detection there that agrees, and one of the two
  detections agrees, within `ghost_ratio` x the pair's own cost, with another hypothesis that could take
  it). Rejected pairs are vetoed and their detections re-matched (twice at most). A single view's
  detections are never a group unless `min_views` is 1.

The whole of it runs compiled (``jit.kernel``, one call per frame set): at these sizes numpy's per-call cost
made up most of the former batched formulation (it was checked against it when replaced: the same groups on
200 random scenes like those of tests/test_backend_association.py).
``edgepose bench backend --json``, association median, lowest of 3 runs (64 / 12: 2), the former and this
alternating, load 0.9-1.7: 4 cameras / 1 person 1.18 -> 0.09 ms, 16 / 6 5.7 -> 0.76 ms, 64 / 12 111 -> 31 ms
(there the pair costs, D^2 / 2 x 17 line-point products, are 3/4 of it). With the track claims (load
7-14): 64 / 12 in a ring where all cameras see everything 2.8 ms (23.2 without claims, same run), along a
long hall (`--site hall`) 0.63 ms; 128 / 24: ring 13.5, hall 1.6 ms.
"""
import math
from typing import Optional, Sequence, Tuple

import numpy as np
from edgepose.proto.camera import CameraRig
from edgepose.proto.joints import BONES, NUM_JOINTS

from .assignment import assign_within
from .camera_kernels import camera_point, to_pixels
from .epipolar import detection_pair_cost, normalised_detections, pair_costs
from .jit import kernel
from .overlap import camera_overlap, check_volume
from .rig_constants import rig_constants

# associate's keywords that the backend config sets (proto/config_backend.py, association.*)
CONFIG_KEYS = ("prune_pairs", "min_depth_m", "max_depth_m", "volume_m", "proposal_gate_m", "two_view_support",
               "plausible_fraction", "bone_ratio_min", "bone_ratio_max", "ghost_ratio", "claim_anchors",
               "member_gate")


def associate(rig: CameraRig, views: Sequence[int], persons: Sequence, gate: float = 0.05, min_conf: float = 0.3,
              min_views: int = 2, min_common: int = 3, refine: bool = True, *,
              predicted: Optional[Tuple[np.ndarray, np.ndarray]] = None, prune_pairs: bool = True,
              min_depth_m: float = 0.3, max_depth_m: float = 30.0, volume_m: Optional[Sequence[float]] = None,
              proposal_gate_m: float = 0.3, two_view_support: bool = True, plausible_fraction: float = 0.8,
              bone_ratio_min: float = 0.5, bone_ratio_max: float = 1.8, ghost_ratio: float = 4.0,
              claim_anchors: int = 6, member_gate: float = 0.1) -> np.ndarray:
    """Groups of detections of the same person across the views of one frame set.

    views[v] is the rig index of view v and persons[v] its detections (``Persons2D``, or anything with
    ``joints`` (P, J, 2) distorted pixels and ``conf`` (P, J)). `gate` is the largest accepted cost
    (normalised units, ~ pixels / focal length), `min_conf` the confidence a joint needs, `min_views` the
    fewest views a group needs, `min_common` the fewest shared confident joints that make two detections
    comparable. With `refine`, a second pass re-matches each view against the hypotheses built from all the
    other views (those seen in three or more of them choosing first), which undoes early mistakes of the greedy
    pass (two-view ambiguities along epipolar lines), and fragments of one person left in disjoint views are
    merged when their mean cost is within the gate.

    The rest is in the module docstring: `predicted` (joints (T, J, 3) m, conf (T, J)) the tracks'
    predictions for this frame set, which claim the detections near their projections first
    (`proposal_gate_m`); `prune_pairs` compares only cameras whose frusta cut to [min_depth_m, max_depth_m]
    (and to `volume_m`, a world box [x_min, y_min, z_min, x_max, y_max, z_max]) overlap; `two_view_support`
    keeps a two-view group only when a track's prediction or its geometry supports it.

    Returns groups (H, V) int64: per group the person index in each view, -1 where not seen; sorted."""
    if len(views) != len(persons):
        raise ValueError(f"associate: {len(views)} views but {len(persons)} detection sets")
    if len(set(views)) != len(views) or not all(0 <= int(c) < len(rig) for c in views):
        raise ValueError(f"associate: views must be distinct rig indices in [0, {len(rig)}), got {list(views)}")
    if not (proposal_gate_m > 0 and 0 <= plausible_fraction <= 1 and 0 < bone_ratio_min < bone_ratio_max
            and ghost_ratio > 0 and claim_anchors >= 2 and member_gate > 0):
        raise ValueError(f"associate: proposal_gate_m={proposal_gate_m!r}, plausible_fraction="
                         f"{plausible_fraction!r}, bone_ratio_min={bone_ratio_min!r}, bone_ratio_max="
                         f"{bone_ratio_max!r}, ghost_ratio={ghost_ratio!r}, claim_anchors={claim_anchors!r}, "
                         f"member_gate={member_gate!r}: expected gates > 0, a fraction in [0, 1], 0 < min < max, a "
                         "ratio > 0 and anchors >= 2")
    joints, conf, counts = _stack_detections(persons)
    if not len(joints):
        return np.zeros((0, len(views)), dtype=np.int64)
    J = joints.shape[1]
    track_joints, track_conf = _check_predicted(predicted, J)
    C = len(rig)
    overlap = camera_overlap(rig, min_depth_m, max_depth_m, volume_m) if prune_pairs else ~np.eye(C, dtype=bool)
    box = check_volume(volume_m)
    volume = np.array(box if box is not None else (-np.inf,) * 3 + (np.inf,) * 3)
    bones, lengths = _LIMBS if J == NUM_JOINTS else _NO_LIMBS
    constants = rig_constants(rig)
    return _associate(joints, conf, counts, np.asarray(views, dtype=np.int64), rig.K, rig.dist, constants.essential,
                      constants.projection, rig.sizes, overlap, track_joints, track_conf, float(min_conf),
                      int(min_common), float(gate), bool(refine), int(min_views), float(proposal_gate_m),
                      bool(two_view_support), float(min_depth_m), float(max_depth_m), volume, bones, lengths,
                      float(bone_ratio_min), float(bone_ratio_max), float(plausible_fraction), float(ghost_ratio),
                      int(claim_anchors), float(member_gate))


def _limbs():
    """The limb bones of ``proto.joints.BONES`` between two COCO-17 joints and at least 0.2 m long (upper and
    lower arms and legs): (B, 2) joint indices and (B,) prior lengths, for the plausibility of a two-view
    group (head bones are too short and virtual points too indirect to judge a person by)."""
    limbs = [b for b in BONES if b.parent < NUM_JOINTS and b.child < NUM_JOINTS and b.length_m >= 0.2]
    return (np.array([[b.parent, b.child] for b in limbs], dtype=np.int64),
            np.array([b.length_m for b in limbs], dtype=np.float64))


_LIMBS = _limbs()
_NO_LIMBS = (np.zeros((0, 2), dtype=np.int64), np.zeros(0))


def _check_predicted(predicted: Optional[Tuple[np.ndarray, np.ndarray]], J: int):
    """The tracks' predicted joints (T, J, 3) and conf (T, J) as contiguous float64 (T = 0 for None); conf 0
    where a joint is not finite."""
    if predicted is None:
        return np.zeros((0, J, 3)), np.zeros((0, J))
    track_joints, track_conf = (np.ascontiguousarray(a, dtype=np.float64) for a in predicted)
    if track_joints.ndim != 3 or track_joints.shape[1:] != (J, 3) or track_conf.shape != track_joints.shape[:2]:
        raise ValueError(f"associate: predicted persons must be joints (T, {J}, 3) and conf (T, {J}), got "
                         f"{track_joints.shape} and {track_conf.shape}")
    return track_joints, np.where(np.isfinite(track_joints).all(-1), track_conf, 0.0)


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
def _associate(joints, conf, counts, views, K, dist, E, proj, sizes, overlap, track_joints, track_conf,
               min_conf: float, min_common: int, gate: float, refine: bool, min_views: int, proposal_gate_m: float,
               two_view_support: bool, min_depth: float, max_depth: float, volume, bones, lengths,
               bone_ratio_min: float, bone_ratio_max: float, plausible_fraction: float, ghost_ratio: float,
               claim_anchors: int, member_gate: float):
    """``associate`` on all views' detections stacked, joints (D, J, 2) and conf (D, J), counts[v] of them
    from view v (rig camera views[v]): the groups (H, V)."""
    V, D = len(views), len(joints)
    view_of, det_of, cams = np.empty(D, dtype=np.int64), np.empty(D, dtype=np.int64), np.empty(D, dtype=np.int64)
    bounds = np.zeros(V + 1, dtype=np.int64)  # view v's detections: bounds[v]:bounds[v + 1]
    for v in range(V):
        bounds[v + 1] = bounds[v] + counts[v]
        for i in range(counts[v]):
            view_of[bounds[v] + i], det_of[bounds[v] + i], cams[bounds[v] + i] = v, i, views[v]
    x, mask = normalised_detections(joints, conf, cams, K, dist, min_conf)
    member = np.full(D, -1)  # hypothesis id of each detection
    fixed = np.zeros(D, dtype=np.bool_)  # claimed by a track (hypothesis id = the track's index)
    if len(track_joints):
        claim_m = np.full(D, np.inf)
        _track_claims(x, mask, bounds, views, proj, K, dist, sizes, track_joints, track_conf, min_depth, max_depth,
                      proposal_gate_m, min_common, member, fixed, claim_m)
        _verify_claims(member, fixed, claim_m, x, mask, cams, E, overlap, gate, min_common, len(track_joints),
                       claim_anchors)
    rows, slot = pair_costs(x, mask, cams, E, min_common, overlap, ~fixed)
    _match_views(member, fixed, view_of, bounds, V, rows, slot, gate, member_gate, 0, V * (2 if refine else 1))
    if refine:
        _merge_fragments(member, view_of, V, rows, slot, gate)
    rounds = 0  # rejected two-view pairs are vetoed and their detections re-matched, at most twice
    while two_view_support and min_views <= 2 and _drop_unsupported(
            member, fixed, view_of, bounds, views, cams, x, mask, rows, slot, proj, K, dist, sizes, track_joints,
            track_conf, gate, ghost_ratio, proposal_gate_m, min_common, min_depth, max_depth, volume, bones,
            lengths, bone_ratio_min, bone_ratio_max, plausible_fraction) and rounds < 2:
        rounds += 1
        _match_views(member, fixed, view_of, bounds, V, rows, slot, gate, member_gate, V, 2 * V)
        _merge_fragments(member, view_of, V, rows, slot, gate)
    return _groups(member, view_of, det_of, V, min_views)


@kernel
def _match_views(member, fixed, view_of, bounds, num_views: int, rows, slot, gate: float, member_gate: float,
                 first: int, stop: int) -> None:
    """Steps first:stop of the view-by-view matching of the unclaimed detections (step s matches view
    s % num_views; steps from num_views on are re-matching, where hypotheses seen in three or more other
    views choose first): each view's detections are assigned to the hypotheses by the Hungarian method on
    the mean pair costs (rows, slot of ``pair_costs``), gated; unmatched ones start new hypotheses."""
    for step in range(first, stop):
        lo, hi = bounds[step % num_views], bounds[step % num_views + 1]
        free = 0
        for d in range(lo, hi):
            free += not fixed[d]
        if free == 0:
            continue
        hyp_ids, cost, seen_in = _hypothesis_costs(member, fixed, view_of, num_views, rows, slot, lo, hi, member_gate)
        if step >= num_views:
            early = cost.copy()
            for h in range(len(hyp_ids)):
                if seen_in[h] < 3:
                    early[h, :] = np.inf
            chosen = assign_within(early, gate)
            for h in range(len(hyp_ids)):
                if chosen[h] >= 0:
                    member[lo + chosen[h]] = hyp_ids[h]
                    cost[:, chosen[h]] = np.inf
                if seen_in[h] >= 3:
                    cost[h, :] = np.inf
        chosen = assign_within(cost, gate)
        for h in range(len(hyp_ids)):
            if chosen[h] >= 0:
                member[lo + chosen[h]] = hyp_ids[h]
        fresh = member.max() + 1
        for d in range(lo, hi):
            if member[d] < 0:
                member[d] = fresh
                fresh += 1


@kernel
def _project_persons(points, point_conf, proj_c, K_c, dist_c, size_c, min_depth: float, max_depth: float,
                     xy, depth) -> int:
    """Normalised projections xy (T, J, 2) and depths depth (T, J) in one camera of the points (T, J, 3) with
    point_conf > 0, depth 0 where not seen (outside [min_depth, max_depth] or the image); returns how many
    points it sees."""
    seen = 0
    for t in range(points.shape[0]):
        for j in range(points.shape[1]):
            depth[t, j] = 0.0
            if not point_conf[t, j] > 0:
                continue
            c0, c1, c2 = camera_point(points[t, j, 0], points[t, j, 1], points[t, j, 2], proj_c)
            if not (min_depth <= c2 <= max_depth and c2 > 0):
                continue
            u, v = to_pixels(c0 / c2, c1 / c2, K_c, dist_c)
            if -0.5 <= u < size_c[0] - 0.5 and -0.5 <= v < size_c[1] - 0.5:
                xy[t, j, 0], xy[t, j, 1], depth[t, j] = c0 / c2, c1 / c2, c2
                seen += 1
    return seen


@kernel
def _view_distances(x, mask, lo: int, hi: int, xy, depth, min_common: int):
    """(T, hi - lo) the mean over joints seen in both of the distance, across the ray and in metres at the
    projected point's depth, between each projected person (xy, depth of ``_project_persons``) and each
    detection lo:hi; inf where fewer than min_common joints are shared."""
    T, J = depth.shape
    out = np.full((T, hi - lo), np.inf)
    for t in range(T):
        for b in range(hi - lo):
            total, count = 0.0, 0
            for j in range(J):
                if mask[lo + b, j] and depth[t, j] > 0:
                    dx, dy = x[lo + b, j, 0] - xy[t, j, 0], x[lo + b, j, 1] - xy[t, j, 1]
                    total += math.sqrt(dx * dx + dy * dy) * depth[t, j]
                    count += 1
            if count >= min_common:
                out[t, b] = total / count
    return out


@kernel
def _track_claims(x, mask, bounds, views, proj, K, dist, sizes, track_joints, track_conf, min_depth: float,
                  max_depth: float, proposal_gate_m: float, min_common: int, member, fixed, claim_m) -> None:
    """Each track claims, in each view that sees its prediction, the detection nearest to the projection
    (one to one per view, within proposal_gate_m): member = the track's index, fixed set, claim_m the
    distance (metres)."""
    T, J = track_conf.shape
    xy, depth = np.zeros((T, J, 2)), np.zeros((T, J))
    for v in range(len(views)):
        lo, hi, c = bounds[v], bounds[v + 1], views[v]
        if hi == lo or _project_persons(track_joints, track_conf, proj[c], K[c], dist[c], sizes[c], min_depth,
                                        max_depth, xy, depth) == 0:
            continue
        distances = _view_distances(x, mask, lo, hi, xy, depth, min_common)
        chosen = assign_within(distances, proposal_gate_m)
        for t in range(T):
            if chosen[t] >= 0:
                d = lo + chosen[t]
                member[d], fixed[d], claim_m[d] = t, True, distances[t, chosen[t]]


@kernel
def _verify_claims(member, fixed, claim_m, x, mask, cams, E, overlap, gate: float, min_common: int, tracks: int,
                   anchors: int) -> None:
    """Release the claimed detections that disagree with the rest of their track's group: each member's
    mean epipolar cost is taken against the group's `anchors` members nearest their projections (all pairs
    of a group seen by 128 cameras cost more than the rest of the association); while the worst exceeds the
    gate, that member goes; a group left with one member goes entirely. Released detections are associated
    like unclaimed ones."""
    for t in range(tracks):
        idx = np.flatnonzero(member == t)
        idx = idx[np.argsort(claim_m[idx])]  # the anchors first
        n = len(idx)
        A = min(n, anchors)
        cost = np.full((n, A), np.nan)
        for i in range(n):
            for k in range(A):
                ca, ck = cams[idx[i]], cams[idx[k]]
                if i != k:
                    cost[i, k] = (detection_pair_cost(x, mask, idx[i], idx[k], E[ca, ck], min_common)
                                  if overlap[ca, ck] else np.inf)
        alive = np.ones(n, dtype=np.bool_)
        left = n
        while left > 1:
            worst, drop = -1.0, -1
            for i in range(n):
                total, count = 0.0, 0
                for k in range(A):
                    if alive[i] and alive[k] and not math.isnan(cost[i, k]):
                        total += cost[i, k]
                        count += 1
                if count and total / count > worst:
                    worst, drop = total / count, i
            if worst <= gate:
                break
            alive[drop] = False
            left -= 1
        for i in range(n):
            if not alive[i] or left < 2:
                member[idx[i]], fixed[idx[i]] = -1, False


@kernel
def _two_view_points(x, mask, a: int, b: int, proj_a, proj_b, points, ok) -> int:
    """Joints confident in detections a and b triangulated as the midpoints of their rays' closest points:
    points (J, 3) world m, ok (J,) 1 where in front of both cameras, else 0; returns how many."""
    n = 0
    for j in range(mask.shape[1]):
        ok[j] = 0.0
        if not (mask[a, j] and mask[b, j]):
            continue
        ra, rb, ca, cb = np.zeros(3), np.zeros(3), np.zeros(3), np.zeros(3)
        for i in range(3):  # rays: centre -R^T t, direction R^T x
            ra[i] = proj_a[0, i] * x[a, j, 0] + proj_a[1, i] * x[a, j, 1] + proj_a[2, i]
            rb[i] = proj_b[0, i] * x[b, j, 0] + proj_b[1, i] * x[b, j, 1] + proj_b[2, i]
            ca[i] = -(proj_a[0, i] * proj_a[0, 3] + proj_a[1, i] * proj_a[1, 3] + proj_a[2, i] * proj_a[2, 3])
            cb[i] = -(proj_b[0, i] * proj_b[0, 3] + proj_b[1, i] * proj_b[1, 3] + proj_b[2, i] * proj_b[2, 3])
        w = ca - cb
        aa, ab, bb, aw, bw = np.dot(ra, ra), np.dot(ra, rb), np.dot(rb, rb), np.dot(ra, w), np.dot(rb, w)
        den = aa * bb - ab * ab
        if den <= 1e-12 * aa * bb:
            continue  # parallel rays
        s, u = (ab * bw - bb * aw) / den, (aa * bw - ab * aw) / den  # depths along the rays (z of R^T x is 1)
        if s <= 0 or u <= 0:
            continue
        for i in range(3):
            points[j, i] = 0.5 * (ca[i] + s * ra[i] + cb[i] + u * rb[i])
        ok[j] = 1.0
        n += 1
    return n


@kernel
def _near_track(points, ok, track_joints, track_conf, gate_m: float, min_common: int) -> bool:
    """Whether the points (J, 3) (ok (J,)) are within gate_m (mean joint distance) of a track's prediction."""
    for t in range(len(track_joints)):
        total, count = 0.0, 0
        for j in range(len(ok)):
            if ok[j] > 0 and track_conf[t, j] > 0:
                total += np.linalg.norm(points[j] - track_joints[t, j])
                count += 1
        if count >= min_common and total / count <= gate_m:
            return True
    return False


@kernel
def _plausible(points, ok, proj_a, proj_b, min_depth: float, max_depth: float, volume, bones, lengths,
               ratio_min: float, ratio_max: float, fraction: float) -> bool:
    """Whether a person triangulated from two views (points (J, 3), ok (J,)) could be one: at least
    `fraction` of its joints within the depth range of both cameras and inside the volume box, and of its
    measured limbs (bones (B, 2), prior lengths (B,)) within [ratio_min, ratio_max] x the prior."""
    inside, n = 0, 0
    for j in range(len(ok)):
        if ok[j] > 0:
            n += 1
            za = camera_point(points[j, 0], points[j, 1], points[j, 2], proj_a)[2]
            zb = camera_point(points[j, 0], points[j, 1], points[j, 2], proj_b)[2]
            good = min_depth <= za <= max_depth and min_depth <= zb <= max_depth
            for i in range(3):
                good = good and volume[i] <= points[j, i] <= volume[3 + i]
            inside += good
    if inside < fraction * n:
        return False
    fit, measured = 0, 0
    for k in range(len(bones)):
        p, c = bones[k, 0], bones[k, 1]
        if ok[p] > 0 and ok[c] > 0:
            measured += 1
            ratio = np.linalg.norm(points[p] - points[c]) / lengths[k]
            fit += ratio_min <= ratio <= ratio_max
    return fit >= fraction * measured


@kernel
def _could_join(d: int, own: int, member, view_of, costs, limit: float) -> bool:
    """Whether detection d (its pair costs costs (D,)) agrees with every comparable member (pair cost within limit) of another
    hypothesis than `own` that has no detection in d's view, i.e. could take d."""
    top = member.max() + 1
    count, blocked = np.zeros(top), np.zeros(top, dtype=np.bool_)
    for e in range(len(member)):
        k = member[e]
        blocked[k] = blocked[k] or view_of[e] == view_of[d] or costs[e] > limit
        count[k] += math.isfinite(costs[e])
    for k in range(top):
        if k != own and not blocked[k] and count[k] > 0:
            return True
    return False


@kernel
def _ghost(a: int, b: int, point, ok, member, view_of, bounds, views, proj, K, dist, sizes, x, mask, rows, slot,
           gate: float, ghost_ratio: float, gate_m: float, min_common: int, min_depth: float, max_depth: float) -> bool:
    """Whether the two-view group of detections a and b (triangulated to point (1, J, 3), ok (1, J)) is an
    epipolar ghost, two people whose rays agree in two views: no other view that should see the point
    (min_common of its joints in its image and depth range) has a detection near its projection (within
    gate_m) that agrees with a and b, at least one such view exists, and a or b agrees with another
    hypothesis that could take it; agreeing is every pair cost within the gate and within ghost_ratio x the
    pair cost of a and b (another person merely near the projection is no sign, and without the last
    condition a real person missed by the other views would go too; agreement merely within the gate is
    the chance of two people near one epipolar line, which the loose gate lets through often)."""
    J = ok.shape[1]
    xy, depth = np.zeros((1, J, 2)), np.zeros((1, J))
    of_a, of_b = rows[slot[a]], rows[slot[b]]  # both unclaimed
    limit = min(gate, ghost_ratio * of_a[b]) if math.isfinite(of_a[b]) else gate
    missing = 0
    for v in range(len(views)):
        c, lo, hi = views[v], bounds[v], bounds[v + 1]
        if v == view_of[a] or v == view_of[b]:
            continue
        if _project_persons(point, ok, proj[c], K[c], dist[c], sizes[c], min_depth, max_depth, xy, depth) < min_common:
            continue
        near = _view_distances(x, mask, lo, hi, xy, depth, min_common)
        for e in range(hi - lo):
            if near[0, e] <= gate_m and not (of_a[lo + e] > limit or of_b[lo + e] > limit):
                return False   # seen there: a detection near the projection that agrees with a and b
        missing += 1
    return missing > 0 and (_could_join(a, member[a], member, view_of, of_a, limit)
                            or _could_join(b, member[b], member, view_of, of_b, limit))


@kernel
def _drop_unsupported(member, fixed, view_of, bounds, views, cams, x, mask, rows, slot, proj, K, dist, sizes,
                      track_joints, track_conf, gate: float, ghost_ratio: float, gate_m: float, min_common: int,
                      min_depth: float, max_depth: float, volume, bones, lengths, ratio_min: float, ratio_max: float,
                      fraction: float) -> int:
    """Split the two-view hypotheses without support into single detections and veto their pair (NaN in
    rows) so that re-matching does not form it again; returns how many. A two-view group stays when a track
    claimed it or its triangulation is near a track's prediction (within gate_m), or else when it is
    plausible (``_plausible``) and not an epipolar ghost (``_ghost``)."""
    D, J = mask.shape
    ids, index = _dense_ids(member)
    H = len(ids)
    size, first, second = np.zeros(H, dtype=np.int64), np.full(H, -1), np.full(H, -1)
    claimed = np.zeros(H, dtype=np.bool_)
    for d in range(D):
        h = index[d]
        if first[h] < 0:
            first[h] = d
        elif second[h] < 0:
            second[h] = d
        size[h] += 1
        claimed[h] = claimed[h] or fixed[d]
    fresh, dropped = member.max() + 1, 0
    point, ok = np.zeros((1, J, 3)), np.zeros((1, J))
    for h in range(H):
        if size[h] != 2 or claimed[h]:
            continue
        a, b = first[h], second[h]
        keep = False
        if _two_view_points(x, mask, a, b, proj[cams[a]], proj[cams[b]], point[0], ok[0]) >= min_common:
            keep = _near_track(point[0], ok[0], track_joints, track_conf, gate_m, min_common) or (
                _plausible(point[0], ok[0], proj[cams[a]], proj[cams[b]], min_depth, max_depth, volume, bones,
                           lengths, ratio_min, ratio_max, fraction)
                and not _ghost(a, b, point, ok, member, view_of, bounds, views, proj, K, dist, sizes, x, mask, rows, slot,
                               gate, ghost_ratio, gate_m, min_common, min_depth, max_depth))
        if not keep:
            member[b] = fresh
            fresh += 1
            dropped += 1
            rows[slot[a], b] = rows[slot[b], a] = np.nan
    return dropped


@kernel
def _hypothesis_costs(member, fixed, view_of, num_views: int, rows, slot, lo: int, hi: int, member_gate: float):
    """Clear the hypotheses of the unclaimed detections lo:hi (one view) in member (D,), then return the ids
    of the hypotheses left (H,), ascending; the cost (H, hi - lo) of each against each of those detections:
    the mean of the comparable (not NaN) pair costs over the hypothesis' members, inf where none, where a
    member's camera does not overlap the detection's or a member's cost exceeds member_gate (one exact pair
    must not carry the detection into a group the others deny), where the detection is claimed or where the hypothesis
    keeps a claimed detection of this view; and in how many views each hypothesis is seen (H,)."""
    for d in range(lo, hi):
        if not fixed[d]:
            member[d] = -1
    hyp_ids, index = _dense_ids(member)
    H, B = len(hyp_ids), hi - lo
    total, count = np.zeros((H, B)), np.zeros((H, B))
    seen = np.zeros((H, num_views), dtype=np.bool_)
    seen_in = np.zeros(H, dtype=np.int64)
    for d in range(len(member)):
        if member[d] >= 0 and not seen[index[d], view_of[d]]:
            seen[index[d], view_of[d]] = True
            seen_in[index[d]] += 1
    for b in range(B):  # per detection its row of pair costs, members in order (the sums' order)
        if fixed[lo + b]:
            continue
        costs = rows[slot[lo + b]]
        for d in range(len(member)):
            if member[d] >= 0:
                value = costs[d]
                if not math.isnan(value):  # inf (cameras that cannot both see a person) vetoes
                    h = index[d]
                    total[h, b] += value if value <= member_gate else np.inf
                    count[h, b] += 1.0
    view = view_of[lo]
    cost = np.empty((H, B))
    for h in range(H):
        for b in range(B):
            usable = count[h, b] > 0 and not fixed[lo + b] and not seen[h, view]
            cost[h, b] = total[h, b] / count[h, b] if usable else np.inf
    return hyp_ids, cost, seen_in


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
def _merge_fragments(member, view_of, num_views: int, rows, slot, gate: float) -> None:
    """Merge in member, cheapest first, hypotheses in disjoint views whose mean pair cost is within the gate:
    the re-matching pass can leave one person as two self-consistent fragments. The groups' cost sums are
    formed once and updated per merge (O(H^2) per merge, not a pass over all detection pairs)."""
    D = len(member)
    ids, index = _dense_ids(member)
    H = len(ids)
    total, count = np.zeros((H, H)), np.zeros((H, H))
    for a in range(D):  # each pair with an unclaimed detection in both orders, as a symmetric matrix would
        if slot[a] < 0:
            continue
        for b in range(D):
            value = rows[slot[a], b]
            if not math.isnan(value):  # inf between cameras that do not overlap: never merged
                total[index[a], index[b]] += value
                count[index[a], index[b]] += 1.0
                if slot[b] < 0:
                    total[index[b], index[a]] += value
                    count[index[b], index[a]] += 1.0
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
                cost = total[i, k] / count[i, k]
                if not cost < best:
                    continue
                shared = False
                for v in range(num_views):
                    if seen[i, v] and seen[k, v]:
                        shared = True
                        break
                if not shared:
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
