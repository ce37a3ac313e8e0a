"""Splitting a site into zones by camera overlap: one backend per zone, border cameras shared.

The graph: cameras are nodes, an edge joins two cameras whose cut frusta overlap (``overlap.camera_overlap``,
the test the association prunes camera pairs with). Its weight is the Jaccard similarity of the two cameras'
closed neighbourhoods (shared overlapping cameras / all overlapping cameras of either): two cameras that see
the same place also share most of the cameras they overlap with, while two that barely touch at the edges of
their views share few. The boolean test alone would weigh both alike.

The cut: recursive spectral bisection (Pothen, Simon and Liou 1990; the classic partitioner of meshes for
parallel machines, which is this problem: balanced work per machine, little traffic across the cuts). A
graph's Fiedler vector (the eigenvector of the second smallest eigenvalue of its normalised Laplacian) orders
its nodes along the graph's longest stretch, so that a cut of the order severs little weight; the order is cut
where the sizes split in the ratio of the zones wanted on each side (within `balance_slack` of it, at the
position with the smallest normalised cut: severed weight over the smaller side's volume), and each side is
cut again until there are `zones` parts. Why not k-means on a k-dimensional spectral embedding: on a long site
(a chain of cameras) it gives zones of uneven size (8 / 10 / 6 cameras of the corridor rig, where bisection
gives 8 / 8 / 8), and its result depends on k-means' seeds. Bisection needs only scipy's dense eigen-solver
(sites have tens to hundreds of cameras) and is deterministic: the sign of each Fiedler vector is fixed (the
lowest-numbered camera first) and ties are ordered by camera index. Each zone then keeps its largest
connected part; cameras cut off from it move to the neighbouring zone they overlap most with, so every zone
is a connected set when the site is.

The borders: a camera of zone A is shared with zone B when its overlap weight with B's cameras is at least
`share_ratio` of its weight with A's own (it looks as much into B as into A), and each pair of neighbouring
zones shares at least `min_shared` cameras each way (those that look most into the other zone): a person
walking across the border is then seen in at least two views by both backends while in the overlap, where the
merger hands it over.
"""
from typing import Dict, List, NamedTuple, Sequence, Tuple

import numpy as np
from edgepose.proto.camera import CameraRig
from scipy.linalg import eigh
from scipy.sparse.csgraph import connected_components

from .overlap import camera_overlap


class Zone(NamedTuple):
    """One zone: its own cameras (`core`, indices into the rig) and the border cameras it shares with its
    neighbours (`shared`: camera index -> the zone it belongs to)."""

    core: Tuple[int, ...]
    shared: Dict[int, int]

    @property
    def cameras(self) -> Tuple[int, ...]:
        """Every camera this zone's backend fuses, in rig order."""
        return tuple(sorted(set(self.core) | set(self.shared)))


def overlap_weights(overlap: np.ndarray) -> np.ndarray:
    """(C, C) edge weights of a boolean overlap matrix: Jaccard similarity of the closed neighbourhoods on
    overlapping pairs, 0 elsewhere and on the diagonal."""
    closed = (overlap | np.eye(len(overlap), dtype=bool)).astype(np.float64)
    shared = closed @ closed.T
    degree = closed.sum(axis=1)
    union = degree[:, None] + degree[None, :] - shared
    return np.where(overlap, shared / np.maximum(union, 1.0), 0.0)


def fiedler_order(weights: np.ndarray) -> np.ndarray:
    """Node indices sorted by the graph's Fiedler vector (normalised Laplacian), lowest-numbered node first."""
    if len(weights) < 2:
        return np.arange(len(weights))
    degree = weights.sum(axis=1)
    scale = 1.0 / np.sqrt(np.maximum(degree, 1e-12))
    laplacian = np.eye(len(weights)) - scale[:, None] * weights * scale[None, :]
    _, vectors = eigh(laplacian, subset_by_index=[1, 1])
    vector = vectors[:, 0] * scale
    if vector[0] > 0:
        vector = -vector
    return np.lexsort((np.arange(len(vector)), np.round(vector, 12)))


def _best_cut(order: np.ndarray, weights: np.ndarray, target: int, slack: int) -> int:
    """The cut position within `slack` of `target` in `order` with the smallest normalised cut."""
    best, best_score = target, np.inf
    volume = weights.sum(axis=1)
    for cut in range(max(1, target - slack), min(len(order) - 1, target + slack) + 1):
        left, right = order[:cut], order[cut:]
        severed = weights[np.ix_(left, right)].sum()
        score = severed / max(min(volume[left].sum(), volume[right].sum()), 1e-12)
        if score < best_score - 1e-12:
            best, best_score = cut, score
    return best


def bisect(members: np.ndarray, weights: np.ndarray, parts: int, slack: float) -> List[np.ndarray]:
    """`members` (camera indices) cut into `parts` groups by recursive spectral bisection."""
    if parts == 1:
        return [np.sort(members)]
    order = members[fiedler_order(weights[np.ix_(members, members)])]
    left_parts = parts // 2
    target = int(round(len(members) * left_parts / parts))
    cut = _best_cut(order, weights, target, int(slack * len(members)))
    return bisect(order[:cut], weights, left_parts, slack) + bisect(order[cut:], weights, parts - left_parts, slack)


def _connect(labels: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """Labels where each zone keeps its largest connected part and the cameras cut off from it join the zone
    they overlap most with; repeated until nothing moves."""
    labels = labels.copy()
    for _ in range(len(labels)):
        moved = False
        for zone in np.unique(labels):
            members = np.flatnonzero(labels == zone)
            count, part = connected_components(weights[np.ix_(members, members)] > 0, directed=False)
            if count == 1:
                continue
            keep = np.argmax(np.bincount(part))
            for camera in members[part != keep]:
                pull = np.array([weights[camera, labels == z].sum() if z != zone else -1.0
                                 for z in range(labels.max() + 1)])
                if pull.max() > 0:
                    labels[camera], moved = int(np.argmax(pull)), True
        if not moved:
            break
    return labels


def _borders(labels: np.ndarray, weights: np.ndarray, share_ratio: float, min_shared: int) -> List[Dict[int, int]]:
    """Per zone: the cameras of other zones it shares (camera -> its own zone)."""
    zones = labels.max() + 1
    pull = np.stack([weights[:, labels == z].sum(axis=1) for z in range(zones)], axis=1)   # (C, zones)
    own = pull[np.arange(len(labels)), labels]
    ratio = pull / np.maximum(own, 1e-12)[:, None]
    shared: List[Dict[int, int]] = [{} for _ in range(zones)]
    for a in range(zones):
        for b in range(zones):
            if a == b:
                continue
            from_b = np.flatnonzero((labels == b) & (pull[:, a] > 0))
            if not len(from_b):
                continue
            order = from_b[np.lexsort((from_b, -ratio[from_b, a]))]   # most pulled into a first, ties by index
            chosen = set(order[:min_shared].tolist()) | set(from_b[ratio[from_b, a] >= share_ratio].tolist())
            shared[a].update({int(c): int(b) for c in chosen})
    return shared


def split_zones(rig: CameraRig, zones: int, *, min_depth_m: float, max_depth_m: float, volume_m=None,
                share_ratio: float = 0.5, min_shared: int = 2, balance_slack: float = 0.0) -> List[Zone]:
    """Split `rig` into `zones` connected zones of overlapping cameras with shared border cameras; zones are
    numbered in the order of their first camera in the rig, so the same rig always gives the same split."""
    if not isinstance(zones, int) or not 1 <= zones <= len(rig):
        raise ValueError(f"--zones {zones!r}: give 1 to {len(rig)} (the number of cameras) zones")
    if not 0 < share_ratio <= 1:
        raise ValueError(f"--share-ratio {share_ratio!r}: a fraction in (0, 1], such as 0.5")
    if min_shared < 0:
        raise ValueError(f"--min-shared {min_shared!r}: a number of cameras >= 0, such as 2")
    weights = overlap_weights(camera_overlap(rig, min_depth_m, max_depth_m, volume_m))
    if not 0 <= balance_slack < 0.5:
        raise ValueError(f"--balance-slack {balance_slack!r}: a fraction of the cameras in [0, 0.5), such as 0.1")
    labels = np.zeros(len(rig), dtype=int)
    for zone, members in enumerate(bisect(np.arange(len(rig)), weights, zones, balance_slack)):
        labels[members] = zone
    labels = _connect(labels, weights)
    order = sorted(set(labels.tolist()), key=lambda z: int(np.flatnonzero(labels == z)[0]))
    if len(order) < zones:
        raise ValueError(f"the overlap graph of {len(rig)} cameras gives only {len(order)} zones, not {zones}: "
                         "ask for fewer")
    labels = np.array([order.index(z) for z in labels])
    shared = _borders(labels, weights, share_ratio, min_shared)
    return [Zone(tuple(np.flatnonzero(labels == z).tolist()), shared[z]) for z in range(zones)]


def severed_overlap(zones: Sequence[Zone], overlap: np.ndarray) -> int:
    """Overlapping camera pairs that no zone holds both cameras of (handed over by the merger alone)."""
    held = np.zeros_like(overlap)
    for zone in zones:
        idx = np.array(zone.cameras)
        held[np.ix_(idx, idx)] = True
    return int(np.sum(np.triu(overlap & ~held)))
