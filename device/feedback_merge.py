"""Feedback from several backends (the zones a border camera belongs to), merged into one Feedback2D per frame.

Both zones track a person in their overlap and both predict it into this view, so their feedback holds the
same person twice. Fusing both would count the backends' prediction twice (eq. 5 applied over itself), and
the second copy could be matched to a neighbouring crop. So, per frame: each backend's prediction for this
frame (`FeedbackReceiver.for_capture`), those still fresh, the newest first; a person of a later one within
`duplicate_share` of its size of a person already taken (mean distance over the joints both hold, paired one
to one) is the same person and is dropped; the rest are added (a person only one zone tracks, seen from this
border camera, still helps). The pipeline's matching then pairs each crop with one person at most.
"""
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np
import zmq
from edgepose.proto import security, wire
from scipy.optimize import linear_sum_assignment

from .feedback import is_fresh
from .feedback_receiver import FeedbackReceiver

MIN_COMMON_JOINTS = 2   # joints two persons must both hold to be compared at all


def same_persons(kept: wire.Persons2D, other: wire.Persons2D, share: float) -> np.ndarray:
    """Indices of `other`'s persons that are one of `kept`'s: paired one to one (Hungarian on the mean distance
    over the joints both hold, at least MIN_COMMON_JOINTS), a pair within `share` x the kept person's size (the
    larger side of its joints' box) being the same person."""
    if len(kept.conf) == 0 or len(other.conf) == 0:
        return np.zeros(0, dtype=np.int64)
    kept_joints, other_joints = np.asarray(kept.joints, dtype=np.float64), np.asarray(other.joints, dtype=np.float64)
    common = (np.asarray(kept.conf) > 0)[:, None] & (np.asarray(other.conf) > 0)[None]   # (K, O, J)
    distance = np.linalg.norm(kept_joints[:, None] - other_joints[None], axis=-1)
    count = common.sum(axis=-1)
    mean = np.where(common, distance, 0.0).sum(axis=-1) / np.maximum(count, 1)
    present = np.asarray(kept.conf) > 0
    low = np.where(present[..., None], kept_joints, np.inf).min(axis=1)
    high = np.where(present[..., None], kept_joints, -np.inf).max(axis=1)
    size = np.max(high - low, axis=-1)   # -inf for a person without joints: nothing is close to it
    close = (count >= MIN_COMMON_JOINTS) & (mean <= share * np.where(np.isfinite(size), size, 0.0)[:, None])
    if not close.any():
        return np.zeros(0, dtype=np.int64)
    ik, io = linear_sum_assignment(np.where(close, mean, 1e12))
    return np.sort(io[close[ik, io]]).astype(np.int64)


def _concatenate(parts: Sequence[wire.Persons2D]) -> wire.Persons2D:
    return wire.Persons2D(*(np.concatenate([np.asarray(getattr(p, name)) for p in parts])
                            for name in wire.Persons2D._fields))


def merge_feedback(picks: Sequence[wire.Feedback2D], capture_ns: int, max_age_s: float, max_ahead_s: float,
                   duplicate_share: float) -> Tuple[wire.Feedback2D, int]:
    """One Feedback2D for the frame captured at `capture_ns` from each backend's prediction for it (`picks`, at
    least one) and how many persons were dropped as another backend's copy. Of the fresh picks (`is_fresh`),
    the newest target's persons first, each later one's less those `same_persons` finds; the target is the
    oldest fresh one's (the age reported is the largest). No pick fresh: the newest (the pipeline finds it
    stale)."""
    fresh = sorted((f for f in picks if is_fresh(f.target_ns, capture_ns, max_age_s, max_ahead_s)),
                   key=lambda f: -f.target_ns)
    if not fresh:
        return max(picks, key=lambda f: f.target_ns), 0
    if len(fresh) == 1:
        return fresh[0], 0
    persons, dropped = fresh[0].persons, 0
    for feedback in fresh[1:]:
        copies = same_persons(persons, feedback.persons, duplicate_share)
        dropped += len(copies)
        keep = np.ones(len(feedback.persons.conf), dtype=bool)
        keep[copies] = False
        persons = _concatenate([persons, wire.Persons2D(*(np.asarray(field)[keep] for field in feedback.persons))])
    return fresh[-1]._replace(persons=persons), dropped


class FeedbackSources:
    """One `FeedbackReceiver` per backend feedback endpoint of this sensor, read as one.

    `poll()` drains them all; `for_capture` gives this frame's feedback (one backend's as it came, several
    merged by `merge_feedback`). Counters: `received`, `superseded`, `malformed` (summed), `duplicates`
    (persons dropped as another backend's copy); `per_endpoint()` by endpoint.
    """

    def __init__(self, endpoints: Sequence[str], sensor_id: str, context: Optional[zmq.Context] = None,
                 socket_security: Optional[security.SocketSecurity] = None, server_key: Optional[bytes] = None):
        self.receivers: List[FeedbackReceiver] = []
        try:
            for endpoint in endpoints:
                self.receivers.append(FeedbackReceiver(endpoint, sensor_id, context=context,
                                                       socket_security=socket_security, server_key=server_key))
        except Exception:
            self.close()
            raise
        self.duplicates = 0

    @property
    def received(self) -> int:
        return sum(r.received for r in self.receivers)

    @property
    def superseded(self) -> int:
        return sum(r.superseded for r in self.receivers)

    @property
    def malformed(self) -> int:
        return sum(r.malformed for r in self.receivers)

    def poll(self) -> Optional[wire.Feedback2D]:
        """Drain every receiver; the newest feedback (by target) any has, None before any."""
        latest = [f for f in (r.poll() for r in self.receivers) if f is not None]
        return max(latest, key=lambda f: f.target_ns) if latest else None

    def for_capture(self, capture_ns: int, max_age_s: float, max_ahead_s: float,
                    duplicate_share: float) -> Optional[wire.Feedback2D]:
        """The feedback for the frame captured at `capture_ns`: each receiver's prediction for it
        (`FeedbackReceiver.for_capture`), merged (`merge_feedback`); None before any feedback."""
        ahead_ns = int(max_ahead_s * 1e9)
        picks = [f for f in (r.for_capture(capture_ns, ahead_ns) for r in self.receivers) if f is not None]
        if len(picks) <= 1:
            return picks[0] if picks else None
        merged, dropped = merge_feedback(picks, capture_ns, max_age_s, max_ahead_s, duplicate_share)
        self.duplicates += dropped
        return merged

    def per_endpoint(self) -> Dict[str, Dict[str, int]]:
        return {r.endpoint: {"received": r.received, "superseded": r.superseded, "malformed": r.malformed}
                for r in self.receivers}

    def close(self) -> None:
        for receiver in self.receivers:
            receiver.close()
