"""Cross-view association of 2D person detections (Tanke et al., iterative greedy matching; DESIGN.md 5).

Hypotheses are seeded with the first view's detections. Each next view is matched against all hypotheses
at once: the cost of (hypothesis, detection) is the mean, over the hypothesis' member detections that share
at least `min_common` confident joints with the detection, of the mean symmetric point-to-epipolar-line
distance over those joints, in normalised image coordinates. Pairs above `gate` are vetoed, the Hungarian
method (scipy) picks the assignment, and unmatched detections start new hypotheses. Hypotheses seen in at
least `min_views` views are the output.
"""
from typing import List, Sequence, Tuple

import numpy as np
from edgepose.proto.camera import CameraRig
from scipy.optimize import linear_sum_assignment

Group = List[Tuple[int, int]]  # (camera index, detection index in that camera), sorted by camera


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


def associate(rig: CameraRig, joints: Sequence[np.ndarray], conf: Sequence[np.ndarray], gate: float = 0.05,
              min_conf: float = 0.3, min_views: int = 2, min_common: int = 3) -> List[Group]:
    """Groups of detections of the same person across the rig's views.

    joints[c] (P_c, J, 2) distorted pixels and conf[c] (P_c, J) of camera c's detections; `gate` the largest
    accepted cost (normalised units, ~ pixels / focal length), `min_conf` the confidence a joint needs,
    `min_views` the fewest views a group needs, `min_common` the fewest shared confident joints that make
    two detections comparable. Groups come sorted by their first member."""
    if len(joints) != len(rig) or len(conf) != len(rig):
        raise ValueError(f"associate: expected one joints and one conf array per camera ({len(rig)}), "
                         f"got {len(joints)} and {len(conf)}")
    E = rig.essential_matrices()
    xs, masks, cams, index = [], [], [], []
    for c, (j, k) in enumerate(zip(joints, conf)):
        j, k = np.asarray(j, dtype=np.float64), np.asarray(k, dtype=np.float64)
        if j.ndim != 3 or j.shape[2] != 2 or k.shape != j.shape[:2]:
            raise ValueError(f"associate: camera {c}: expected joints (P, J, 2) and conf (P, J), "
                             f"got {j.shape} and {k.shape}")
        ok = (k > min_conf) & np.isfinite(j).all(-1)
        xn = rig[c].undistort_points(np.where(ok[..., None], j, 0.0))
        xs.append(np.concatenate([xn, np.ones(xn.shape[:-1] + (1,))], axis=-1))
        masks.append(ok)
        cams.append(np.full(len(j), c))
        index.append(np.arange(len(j)))
    x, mask, cam, det = (np.concatenate(a) for a in (xs, masks, cams, index))
    # Membership of each detection (rows of x) in a hypothesis, grown view by view.
    member = np.full(len(x), -1)
    hypotheses: List[List[int]] = []
    offset = 0
    for c in range(len(rig)):
        rows = np.arange(offset, offset + len(xs[c]))
        offset += len(xs[c])
        if not len(rows):
            continue
        seen = np.flatnonzero(member >= 0)
        matched = np.zeros(len(rows), dtype=bool)
        if len(seen):
            pair = epipolar_costs(E[cam[seen], c], x[seen], mask[seen], x[rows], mask[rows], min_common)
            onehot = (member[seen][None, :] == np.arange(len(hypotheses))[:, None]).astype(np.float64)
            comparable = np.isfinite(pair)
            total = onehot.dot(np.where(comparable, pair, 0.0))
            count = onehot.dot(comparable.astype(np.float64))
            cost = np.where(count > 0, total / np.maximum(count, 1.0), np.inf)  # (H, B)
            allowed = cost <= gate
            h_idx, b_idx = linear_sum_assignment(np.where(allowed, cost, 1e6))
            for h, b in zip(h_idx, b_idx):
                if allowed[h, b]:
                    hypotheses[h].append(rows[b])
                    member[rows[b]] = h
                    matched[b] = True
        for b in np.flatnonzero(~matched):
            member[rows[b]] = len(hypotheses)
            hypotheses.append([rows[b]])
    groups = [[(int(cam[r]), int(det[r])) for r in h] for h in hypotheses if len(h) >= min_views]
    return sorted(groups)


def gather(groups: Sequence[Group], joints: Sequence[np.ndarray], conf: Sequence[np.ndarray],
           cov: Sequence[np.ndarray]) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-camera detections -> triangulation input (G, J, C, 2), (G, J, C), (G, J, C, 3) for the groups.

    Views a group does not include get confidence 0 (and zeros for joints and covariances)."""
    C = len(joints)
    J = np.shape(joints[0])[1] if C else 0
    offsets = np.concatenate([[0], np.cumsum([len(j) for j in joints])])
    flat = [np.concatenate([np.reshape(a, (-1, J) + tail) for a in arrays])
            for arrays, tail in ((joints, (2,)), (conf, ()), (cov, (3,)))]
    members = np.array([(g, c, offsets[c] + p) for g, group in enumerate(groups) for c, p in group],
                       dtype=np.int64).reshape(-1, 3)
    out = [np.zeros((len(groups), J, C) + tail) for tail in ((2,), (), (3,))]
    for target, source in zip(out, flat):
        target[members[:, 0], :, members[:, 1]] = source[members[:, 2]]
    return out[0], out[1], out[2]
