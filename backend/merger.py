"""The zones' merger: the zone backends' Skeletons3D of one instant -> one Skeletons3D of the whole site, each
person once, with a global id that a person keeps while any zone tracks it.

Three steps per instant, each a small function of its own:

- ``ZoneSync`` groups the zones' messages by time (as ``sync.FrameSync`` groups the sensors' frames): a set is
  complete when every zone heard from lately has delivered a message within `max_skew` of the set's time,
  or when `max_wait` has passed since the set's first message arrived.
- ``pair_costs`` and ``Merger._groups`` pair the persons two zones see in their overlap: the zone backends' tracks, brought to the
  set's time by their own velocity, compared by the mean over common joints of the Mahalanobis distance with
  the sum of the two zones' covariances (plus `sigma_floor_m` each, in quadrature: the two zones share border
  cameras, so their errors are correlated and their covariances alone overstate the certainty), gated by
  `gate_sigmas` and a mean distance of at most `max_distance_m`, one-to-one by Hungarian on that distance.
  Hysteresis at the borders: two zone tracks already linked to one global id stay paired while their mean
  distance stays below the looser `release_m`, so a person on the border does not flicker between one and
  two ids as the zones' estimates wander.
- ``Merger.merge`` joins the pairs into persons (a person holds at most one track per zone), gives each person
  a global id (the id of its oldest link: the zone track that has carried one global id the longest), and
  fuses the members joint by joint: the estimate with the smallest covariance (trace), not an information
  sum, because the zones' estimates share border views and are not independent.

Links (zone, zone track id) -> global id expire `max_age_s` after the zone last published the track; a global
id lives while any of its links does. A person none of whose zone tracks is linked yet (a zone track born
again at a border, or the set lacks the message of the zone that tracks it) takes the id of a person lost at
most `reacquire_s` ago whose centre, moved on by its velocity, is within `max_distance_m`: a zone's hiccup
does not become a new identity.
"""
from collections import deque
from dataclasses import dataclass
from typing import Deque, Dict, List, NamedTuple, Optional, Sequence, Tuple

import numpy as np
from edgepose.proto.wire import Skeletons3D
from scipy.optimize import linear_sum_assignment

from .covariances import unpack

UNMATCHED = 1e6
MAX_QUEUE = 64    # messages a zone may be ahead by before its oldest is dropped (a stalled set)


class ZoneMessage(NamedTuple):
    """One zone backend's Skeletons3D and when the merger received it (wall clock, ns)."""

    zone: int
    skeletons: Skeletons3D
    received_ns: int


class ZoneSync:
    """Messages of `zones` zones -> sets of at most one message per zone at (nearly) one time."""

    def __init__(self, zones: int, *, max_skew_ns: int, max_wait_ns: int, zone_timeout_ns: int):
        self.queues: List[Deque[ZoneMessage]] = [deque() for _ in range(zones)]
        self.heard_ns: List[Optional[int]] = [None] * zones
        self.max_skew_ns, self.max_wait_ns, self.zone_timeout_ns = max_skew_ns, max_wait_ns, zone_timeout_ns
        self.last_time_ns: Optional[int] = None
        self.late = 0          # messages at or before a time already published: dropped
        self.overflow = 0      # messages dropped because their zone ran MAX_QUEUE ahead
        self.incomplete = 0    # sets published without a zone that was heard from lately

    def push(self, message: ZoneMessage) -> None:
        self.heard_ns[message.zone] = message.received_ns
        if self.last_time_ns is not None and message.skeletons.time_ns <= self.last_time_ns:
            self.late += 1
            return
        queue = self.queues[message.zone]
        if len(queue) >= MAX_QUEUE:
            queue.popleft()
            self.overflow += 1
        queue.append(message)

    def pop(self, now_ns: int) -> Optional[List[ZoneMessage]]:
        """The next complete set (oldest first), or None while it may still grow."""
        heads = [q[0] for q in self.queues if q]
        if not heads:
            return None
        pivot = min(m.skeletons.time_ns for m in heads)
        members = [m for m in heads if m.skeletons.time_ns <= pivot + self.max_skew_ns]
        waiting = [z for z, q in enumerate(self.queues) if not q and self.heard_ns[z] is not None
                   and now_ns - self.heard_ns[z] < self.zone_timeout_ns]
        if waiting and now_ns - min(m.received_ns for m in members) < self.max_wait_ns:
            return None
        self.incomplete += bool(waiting)
        for m in members:
            self.queues[m.zone].popleft()
        self.last_time_ns = max(m.skeletons.time_ns for m in members)
        return members


@dataclass(frozen=True)
class MatchParams:
    """The association's thresholds (the merger config's `association` section)."""

    gate_sigmas: float = 3.0
    max_distance_m: float = 0.5
    release_m: float = 1.0
    sigma_floor_m: float = 0.1
    min_joints: int = 2
    absorb_m: float = 0.25
    max_extrapolation_s: float = 0.1


class Tracks(NamedTuple):
    """One zone's persons at the set's time: keys (zone, zone id), joints (P, J, 3), full covariances
    (P, J, 3, 3), conf (P, J), and the global id each is linked to (-1: none)."""

    keys: List[Tuple[int, int]]
    joints: np.ndarray
    cov: np.ndarray
    conf: np.ndarray
    gids: np.ndarray


def pair_costs(a: Tracks, b: Tracks, params: MatchParams) -> np.ndarray:
    """(A, B) mean joint distance in metres of the pairs that may match, UNMATCHED for the others."""
    both = (a.conf[:, None] > 0) & (b.conf[None] > 0)                           # (A, B, J)
    count = both.sum(axis=-1)
    delta = a.joints[:, None] - b.joints[None]                                   # (A, B, J, 3)
    spread = a.cov[:, None] + b.cov[None] + 2 * params.sigma_floor_m ** 2 * np.eye(3)
    sigmas = np.sqrt(np.einsum("...i,...i->...", delta, np.linalg.solve(spread, delta[..., None])[..., 0]))
    metres = np.linalg.norm(delta, axis=-1)
    mean_sigmas = np.where(both, sigmas, 0.0).sum(axis=-1) / np.maximum(count, 1)
    mean_m = np.where(both, metres, 0.0).sum(axis=-1) / np.maximum(count, 1)
    linked = (a.gids[:, None] >= 0) & (a.gids[:, None] == b.gids[None])
    fresh = (mean_sigmas <= params.gate_sigmas) & (mean_m <= params.max_distance_m)
    allowed = (count >= params.min_joints) & (fresh | (linked & (mean_m <= params.release_m)))
    return np.where(allowed, mean_m, UNMATCHED)


class Seen(NamedTuple):
    """Where a global person was last published: time, centre (mean of its joints) and centre velocity."""

    time_ns: int
    centre: np.ndarray
    velocity: np.ndarray


class Link(NamedTuple):
    gid: int
    since_ns: int     # when this zone track took this global id
    seen_ns: int      # when the zone last published it


class Merger:
    """The global ids and the merge of one set of zone messages into one Skeletons3D."""

    def __init__(self, params: MatchParams = MatchParams(), *, max_age_s: float = 1.0, reacquire_s: float = 1.0):
        if not max_age_s > 0:
            raise ValueError(f"ids.max_age_s {max_age_s!r}: give a positive number of seconds, such as 1.0")
        if not 0 <= reacquire_s <= max_age_s:
            raise ValueError(f"ids.reacquire_s {reacquire_s!r}: give 0 to ids.max_age_s ({max_age_s}) seconds")
        self.params, self.max_age_ns, self.reacquire_ns = params, int(max_age_s * 1e9), int(reacquire_s * 1e9)
        self.links: Dict[Tuple[int, int], Link] = {}
        self.seen: Dict[int, Seen] = {}
        self._previous: Dict[Tuple[int, int], Tuple[int, np.ndarray, np.ndarray]] = {}   # time, joints, conf
        self.next_gid = 1
        self.pairs = 0        # zone tracks paired with another zone's (persons seen in an overlap)
        self.relinked = 0     # zone tracks whose global id changed (a merge of two ids, or a release)
        self.reacquired = 0   # persons without a link that took the id of a person lost nearby
        self.absorbed = 0     # lone zone tracks that joined a person (a zone's second track of one body)

    def _tracks(self, message: ZoneMessage, time_ns: int) -> Tracks:
        s = message.skeletons
        keys = [(message.zone, int(i)) for i in s.ids]
        joints = np.asarray(s.joints, dtype=np.float64).copy()
        conf = np.asarray(s.conf, dtype=np.float64)
        ahead_s = (time_ns - s.time_ns) / 1e9
        if ahead_s and abs(ahead_s) <= self.params.max_extrapolation_s:
            for p, key in enumerate(keys):
                before = self._previous.get(key)
                if before is not None and 0 < s.time_ns - before[0] <= self.max_age_ns:
                    both = (conf[p] > 0) & (before[2] > 0)
                    velocity = (joints[p] - before[1]) / ((s.time_ns - before[0]) / 1e9)
                    joints[p] += np.where(both[:, None], velocity * ahead_s, 0.0)
        for p, key in enumerate(keys):
            self._previous[key] = (s.time_ns, np.asarray(s.joints[p], dtype=np.float64), conf[p])
        gids = np.array([self.links[k].gid if k in self.links else -1 for k in keys], dtype=np.int64)
        return Tracks(keys, joints, unpack(s.cov), conf, gids)

    def _same_body(self, tracks: Sequence[Tracks], a: List[Tuple[int, int]], b: List[Tuple[int, int]]) -> bool:
        """Whether persons a and b (lists of (zone, index)) may be one: their tracks of a common zone (one zone
        backend publishing one person twice) lie within `absorb_m` of each other (two bodies cannot)."""
        for za, pa in a:
            for zb, pb in b:
                if za == zb:
                    t = tracks[za]
                    both = (t.conf[pa] > 0) & (t.conf[pb] > 0)
                    gap = np.linalg.norm(t.joints[pa] - t.joints[pb], axis=-1)[both]
                    if len(gap) < self.params.min_joints or gap.mean() > self.params.absorb_m:
                        return False
        return True

    def _groups(self, tracks: Sequence[Tracks]) -> List[List[Tuple[int, int]]]:
        """Persons as lists of (zone position in `tracks`, person index): zone tracks paired one-to-one across
        zones by Hungarian on ``pair_costs``; a pair whose persons already hold tracks of one zone joins them
        only when those tracks are one body (``_same_body``), and so does a track left alone with the person
        of its nearest track of another zone: a zone backend that publishes a person twice (two tracks at the
        edge of its views) must not make the merger publish it twice."""
        members = {(z, p): [(z, p)] for z, t in enumerate(tracks) for p in range(len(t.keys))}
        root = {node: node for node in members}

        def join(a, b) -> None:
            ra, rb = root[a], root[b]
            if ra == rb:
                return
            for node in members[rb]:
                root[node] = ra
            members[ra] += members.pop(rb)

        costs: Dict[Tuple[int, int], np.ndarray] = {}
        for za in range(len(tracks)):
            for zb in range(za + 1, len(tracks)):
                if not len(tracks[za].keys) or not len(tracks[zb].keys):
                    continue
                costs[za, zb] = cost = pair_costs(tracks[za], tracks[zb], self.params)
                for pa, pb in zip(*linear_sum_assignment(cost)):
                    a, b = (za, int(pa)), (zb, int(pb))
                    if cost[pa, pb] < UNMATCHED and self._same_body(tracks, members[root[a]], members[root[b]]):
                        self.pairs += root[a] != root[b]
                        join(a, b)
        for node in [n for n, group in members.items() if len(group) == 1]:
            z, p = node
            nearest = [(cost[p, q], (zb, q)) for (za, zb), cost in costs.items() if za == z
                       for q in range(cost.shape[1])]
            nearest += [(cost[q, p], (za, q)) for (za, zb), cost in costs.items() if zb == z
                        for q in range(cost.shape[0])]
            best_cost, best = min(nearest, default=(UNMATCHED, None))
            if best_cost < UNMATCHED and root[best] != node and \
                    self._same_body(tracks, [node], members[root[best]]):
                join(best, node)
                self.absorbed += 1
        return [sorted(group) for _, group in sorted(members.items())]

    def _reacquire(self, centres: np.ndarray, time_ns: int, taken: set) -> Dict[int, int]:
        """Person index -> the global id of a person lost at most `reacquire_s` ago whose centre, moved on by
        its velocity, lies within `max_distance_m` of the person's (one-to-one, nearest first)."""
        lost = [(gid, seen) for gid, seen in self.seen.items()
                if gid not in taken and 0 < time_ns - seen.time_ns <= self.reacquire_ns]
        if not lost or not len(centres):
            return {}
        expected = np.array([seen.centre + seen.velocity * (time_ns - seen.time_ns) / 1e9 for _, seen in lost])
        cost = np.linalg.norm(centres[:, None] - expected[None], axis=-1)
        rows, cols = linear_sum_assignment(cost)
        return {int(r): lost[c][0] for r, c in zip(rows, cols) if cost[r, c] <= self.params.max_distance_m}

    def _assign_ids(self, keys: List[List[Tuple[int, int]]], centres: np.ndarray, time_ns: int) -> List[int]:
        """A global id per person: its members' oldest link first; a person without one (new zone tracks only,
        or links all taken by persons with older ones: a released pair) takes the id of a person lost nearby
        (a zone's message missing from the set, a zone track born again at a border), else a new id."""
        claims = sorted((self.links[k].since_ns, self.links[k].gid, g) for g, members in enumerate(keys)
                        for k in members if k in self.links)
        gids: List[int] = [-1] * len(keys)
        taken = set()
        for _, gid, g in claims:
            if gids[g] < 0 and gid not in taken:
                gids[g] = gid
                taken.add(gid)
        unassigned = [g for g in range(len(keys)) if gids[g] < 0]
        for index, gid in self._reacquire(centres[unassigned], time_ns, taken).items():
            gids[unassigned[index]] = gid
            self.reacquired += 1
        for g, members in enumerate(keys):
            if gids[g] < 0:
                gids[g], self.next_gid = self.next_gid, self.next_gid + 1
            for k in members:
                old = self.links.get(k)
                kept = old is not None and old.gid == gids[g]
                self.relinked += old is not None and not kept
                self.links[k] = Link(gids[g], old.since_ns if kept else time_ns, time_ns)
        return gids

    def _remember(self, gids: Sequence[int], centres: np.ndarray, time_ns: int) -> None:
        """Each published person's centre and its velocity (the mean of the last step's and the one before)."""
        for gid, centre in zip(gids, centres):
            before = self.seen.get(gid)
            velocity = np.zeros(3)
            if before is not None and time_ns > before.time_ns:
                step = (centre - before.centre) / ((time_ns - before.time_ns) / 1e9)
                velocity = 0.5 * (before.velocity + step)
            self.seen[gid] = Seen(time_ns, centre, velocity)

    def merge(self, messages: Sequence[ZoneMessage]) -> Skeletons3D:
        """One set of zone messages (``ZoneSync.pop``) -> the site's persons with global ids."""
        time_ns = min(m.skeletons.time_ns for m in messages)
        tracks = [self._tracks(m, time_ns) for m in messages]
        groups = self._groups(tracks)
        J = messages[0].skeletons.joints.shape[1]
        joints, cov, conf = np.zeros((len(groups), J, 3)), np.zeros((len(groups), J, 6)), np.zeros((len(groups), J))
        for g, group in enumerate(groups):
            members = [(messages[z].skeletons, tracks[z], p) for z, p in group]
            trace = np.stack([np.where(t.conf[p] > 0, np.trace(t.cov[p], axis1=-2, axis2=-1), np.inf)
                              for _, t, p in members])                          # (members, J)
            best = np.argmin(trace, axis=0)
            for m, (s, t, p) in enumerate(members):
                use = best == m
                joints[g, use], cov[g, use], conf[g, use] = t.joints[p, use], s.cov[p, use], s.conf[p, use]
        present = conf > 0
        centres = np.where(present[..., None], joints, 0.0).sum(axis=1) / np.maximum(present.sum(axis=1), 1)[:, None]
        gids = self._assign_ids([[tracks[z].keys[p] for z, p in group] for group in groups], centres, time_ns)
        self._remember(gids, centres, time_ns)
        self._expire(time_ns)
        capture: Dict[str, int] = {}
        for m in messages:
            capture.update(m.skeletons.capture_ns)
        return Skeletons3D(time_ns, capture, np.array(gids, dtype=np.int64), joints, cov, conf)

    def _expire(self, time_ns: int) -> None:
        oldest = time_ns - self.max_age_ns
        self.links = {k: v for k, v in self.links.items() if v.seen_ns >= oldest}
        self._previous = {k: v for k, v in self._previous.items() if v[0] >= oldest}
        self.seen = {k: v for k, v in self.seen.items() if v.time_ns >= oldest}
