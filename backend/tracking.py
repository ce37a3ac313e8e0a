"""Person tracking over frame sets (norfair style: distances, matching and track bookkeeping as small
functions). Persistent ids: Hungarian assignment on the mean joint distance between each track's
constant-velocity prediction and each 3D person, normalised per joint by a velocity sigma x dt, gated in
metres, then the persons and tracks it leaves unmatched within a gate that widens with the time a track is
unseen (``reacquire``); tracks are published after `min_hits` observations, live `max_age_s` unobserved,
tracks that land on the same person are merged (the older id stays), and ids are never reused.

The numbers are compiled kernels over the tracks' stacked histories (``History``): prediction, distances,
gate and (for disjoint gated pairs) the assignment in one call per frame set, one more to observe. Measured
with `edgepose bench backend` (CPU ms of the tracking stage, numpy -> kernels, runs alternating, load 3-4.5):
4 cameras / 1 person 0.38 -> 0.07, 16 / 6 0.70 -> 0.14, 64 / 12 1.20 -> 0.28.

Each joint of a track keeps its own history of the frames it was measured in, so its velocity and prediction
come from measurements only (never from the skeleton model's fill-in of an occluded joint); a joint unmeasured
for `max_unseen_s` is no longer predicted, fed back or (through the skeleton model) published.

Pipeline use (the skeleton model is warm-started from the matched tracks' predictions, its motion prior):
    matches = tracker.match(t, joints, conf)
    prior = tracker.predict_for(matches, t)
    fitted = skeleton_model.fit(joints, cov, conf, *prior, bones=tracker.bones_for(matches))
    ids = tracker.update(t, *fitted, matches=matches, measured=conf > 0, triangulated=(joints, cov))
    predicted = [tracker.predict(delays.plan(name, t, now)[0]) for name in rig.names]   # DelayEstimator
    ahead = [np.stack(field) for field in zip(*(p for _, p in predicted))]        # (C, P, ...) per field
    views = prediction.reproject(rig, *ahead, predicted[0][0])                    # one Persons2D per camera
"""
from typing import List, NamedTuple, Optional, Tuple

import numpy as np
from edgepose.proto.joints import NUM_JOINTS
from scipy.optimize import linear_sum_assignment

from . import bone_lengths
from .bone_lengths import BoneLearning, BoneStats
from .jit import kernel
from .prediction import Prediction, extrapolate
from .skeleton_model import BoneLengths

# Per-joint velocity sigma (m/s, COCO-17 order): how fast each joint plausibly departs from constant
# velocity within a second; head and torso move slowest, wrists and ankles fastest.
JOINT_SPEED_SIGMA = np.array([0.8] * 7 + [1.5, 1.5, 2.5, 2.5] + [0.8, 0.8, 1.5, 1.5, 2.5, 2.5])


def mean_joint_distance(a: np.ndarray, a_conf: np.ndarray, b: np.ndarray, b_conf: np.ndarray,
                        scale: Optional[np.ndarray] = None) -> np.ndarray:
    """(A, D) mean over the joints seen in both of |a - b| (/ scale (A, J) when given) between persons a
    (A, J, 3) and b (D, J, 3); inf where two persons share no joint."""
    a, a_conf, b, b_conf = (np.ascontiguousarray(x, dtype=np.float64) for x in (a, a_conf, b, b_conf))
    if a.shape[1:] != b.shape[1:] or a_conf.shape != a.shape[:2] or b_conf.shape != b.shape[:2]:
        raise ValueError(f"persons {a.shape}, {b.shape} with confidences {a_conf.shape}, {b_conf.shape}: "
                         "expected (A, J, 3), (D, J, 3), (A, J), (D, J)")
    if scale is None:
        return _mean_joint_distances(a, a_conf, b, b_conf, np.ones(a_conf.shape))[0]
    scale = np.ascontiguousarray(scale, dtype=np.float64)
    if scale.shape != a_conf.shape or not (scale > 0).all():
        raise ValueError(f"distance scale has shape {scale.shape}, minimum {scale.min(initial=np.inf)}: expected "
                         f"{a_conf.shape}, all > 0")
    return _mean_joint_distances(a, a_conf, b, b_conf, scale)[1]


@kernel
def _mean_joint_distances(a, a_conf, b, b_conf, scale):
    """``mean_joint_distance`` pair by pair, plain and scaled at once (the tracker gates on the one and
    assigns on the other)."""
    A, J = a_conf.shape
    D = len(b)
    plain, scaled = np.full((A, D), np.inf), np.full((A, D), np.inf)
    for i in range(A):
        for k in range(D):
            total, total_scaled, count = 0.0, 0.0, 0
            for j in range(J):
                if a_conf[i, j] > 0 and b_conf[k, j] > 0:
                    dx, dy, dz = a[i, j, 0] - b[k, j, 0], a[i, j, 1] - b[k, j, 1], a[i, j, 2] - b[k, j, 2]
                    distance = np.sqrt(dx * dx + dy * dy + dz * dz)
                    total += distance
                    total_scaled += distance / scale[i, j]
                    count += 1
            if count:
                plain[i, k], scaled[i, k] = total / count, total_scaled / count
    return plain, scaled


@kernel
def _track_costs(times, history_joints, history_conf, cov, seen, time_ns, frames, growth_sigma, max_unseen_ns,
                 joints, conf, speed_sigma, floor_m, gate_m):
    """What Tracker.match weighs, in one compiled call: the tracks' predictions at time_ns (``extrapolate``,
    with the motion prior's covariance: growth_sigma, no extra noise), their scaled mean joint distances to the
    persons (joints (D, J, 3), conf (D, J)) over every joint the track has measured, the pairs within the
    gate (plain distance <= gate_m), where those are disjoint the assignment (``_disjoint_pairs``), and the
    pairs within the re-acquisition gate (plain distance <= the mean over the shared joints of
    sqrt(gate_m^2 + (speed_sigma[j] dt)^2)). The scale of joint j of a track unobserved for dt seconds is
    sqrt(floor_m^2 + (speed_sigma[j] dt)^2) m."""
    mean, grown, predicted_conf = extrapolate(times, history_joints, history_conf, cov, time_ns, time_ns, frames,
                                              0.0, growth_sigma, max_unseen_ns)
    T, J = predicted_conf.shape
    scale, widened = np.empty((T, J)), np.empty((T, J))
    for i in range(T):
        dt = max(time_ns - seen[i], 0) * 1e-9
        for j in range(J):
            scale[i, j] = np.hypot(floor_m, speed_sigma[j] * dt)
            widened[i, j] = np.hypot(gate_m, speed_sigma[j] * dt)
    measured = np.ascontiguousarray(history_conf[:, -1])
    plain, scaled = _mean_joint_distances(mean, measured, joints, conf, scale)
    allowed = plain <= gate_m
    reachable = np.isfinite(plain) & (plain <= _shared_means(measured, conf, widened))   # inf: no joint shared
    assigned, unambiguous = _disjoint_pairs(allowed)
    return mean, grown, predicted_conf, scaled, allowed, assigned, unambiguous, reachable


@kernel
def _shared_means(a_conf, b_conf, values):
    """(A, D) the mean of values (A, J) over the joints seen in both a (A, J) and b (D, J); inf where none."""
    A, J = a_conf.shape
    out = np.full((A, len(b_conf)), np.inf)
    for i in range(A):
        for k in range(len(b_conf)):
            total, count = 0.0, 0
            for j in range(J):
                if a_conf[i, j] > 0 and b_conf[k, j] > 0:
                    total += values[i, j]
                    count += 1
            if count:
                out[i, k] = total / count
    return out


def reacquire(matches: np.ndarray, cost: np.ndarray, reachable: np.ndarray) -> np.ndarray:
    """`matches` (D,) with the persons left without a track (-1) assigned, by ``match`` on `cost` (T, D) over
    the `reachable` pairs, to the tracks left without a person: the second stage of a matching cascade (as
    DeepSORT's). A person who turned or stopped while unseen departs from the constant-velocity prediction by
    about speed_sigma x dt (in the shelf demo 0.63 m after 0.73 s unseen), beyond the fixed gate, and would
    get a new, unpublished id while the own track still lives; but the scaled cost favours the uncertain
    tracks, so the widened gate may only take what the gated first stage left."""
    persons = np.flatnonzero(matches < 0)
    if not len(persons) or len(persons) == len(matches) and not reachable.any():   # the usual cases
        return matches
    tracks = np.setdiff1d(np.arange(len(cost)), matches[matches >= 0])
    if not len(tracks) or not reachable[np.ix_(tracks, persons)].any():
        return matches
    taken = match(cost[np.ix_(tracks, persons)], reachable[np.ix_(tracks, persons)])
    out = matches.copy()
    out[persons[taken >= 0]] = tracks[taken[taken >= 0]]
    return out


def match(cost: np.ndarray, allowed: np.ndarray) -> np.ndarray:
    """Hungarian assignment on `cost` (A, D) over the allowed pairs: each column's matched row, or -1."""
    result, unambiguous = _disjoint_pairs(np.ascontiguousarray(allowed, dtype=np.bool_))
    if not unambiguous:
        result[:] = -1
        finite = np.where(allowed, cost, 0.0)
        big = 1.0 + 2.0 * np.abs(finite).max() * max(cost.shape)
        rows, cols = linear_sum_assignment(np.where(allowed, finite, big))
        ok = allowed[rows, cols]
        result[cols[ok]] = rows[ok]
    return result


@kernel
def _disjoint_pairs(allowed):
    """Each column's row when no row or column has more than one allowed pair (the usual case: persons far
    apart), and True; else False. Disjoint allowed pairs are the assignment: the disallowed pairs cost more
    than all allowed ones together, so the optimum takes every allowed pair it can."""
    A, D = allowed.shape
    result, taken = np.full(D, -1, dtype=np.int64), np.zeros(A, dtype=np.bool_)
    for k in range(D):
        for i in range(A):
            if allowed[i, k]:
                if result[k] >= 0 or taken[i]:
                    return result, False
                result[k] = i
                taken[i] = True
    return result, True


class Track:
    """One person's identity over time: id, hit count and whether it is published. Its observations are
    the row of the Tracker's History at its position in Tracker.tracks."""

    def __init__(self, track_id: int):
        self.id = track_id
        self.hits = 0
        self.published = False


class History(NamedTuple):
    """Per track and joint the last H frames the joint was measured in, oldest first (before the first: time
    0, confidence 0): times (T, H, J) ns, joints (T, H, J, 3), conf (T, H, J), the latest measured packed
    covariances (T, J, 6), and the time each track was last observed (T,). Stacked over the tracks so that
    predicting and observing them are single compiled calls."""

    times: np.ndarray
    joints: np.ndarray
    conf: np.ndarray
    cov: np.ndarray
    seen: np.ndarray

    @classmethod
    def empty(cls, tracks: int, history: int) -> "History":
        return cls(np.zeros((tracks, history, NUM_JOINTS), dtype=np.int64),
                   np.zeros((tracks, history, NUM_JOINTS, 3)), np.zeros((tracks, history, NUM_JOINTS)),
                   np.zeros((tracks, NUM_JOINTS, 6)), np.zeros(tracks, dtype=np.int64))

    def select(self, rows: np.ndarray) -> "History":
        return History(*(field[rows] for field in self))

    def extend(self, tracks: int) -> "History":
        """With `tracks` empty rows appended."""
        new = History.empty(tracks, self.times.shape[1])
        return History(*(np.concatenate([old, more]) for old, more in zip(self, new)))


@kernel
def _observe(times, joints, conf, cov, seen, rows, time_ns, new_joints, new_cov, new_conf, measured):
    """Append the measured joints of observation d (joints, packed cov, conf at time_ns; measured (D, J)) to
    the joint histories of row rows[d], each dropping its oldest; the row was seen at time_ns."""
    H, J = times.shape[1], times.shape[2]
    for d in range(len(rows)):
        r = rows[d]
        seen[r] = time_ns
        for j in range(J):
            if not measured[d, j]:
                continue
            for h in range(H - 1):
                times[r, h, j] = times[r, h + 1, j]
                joints[r, h, j] = joints[r, h + 1, j]
                conf[r, h, j] = conf[r, h + 1, j]
            times[r, H - 1, j] = time_ns
            joints[r, H - 1, j] = new_joints[d, j]
            conf[r, H - 1, j] = new_conf[d, j]
            cov[r, j] = new_cov[d, j]


class Tracker:
    """Persistent person ids for 3D skeletons (see the module docstring for the call order).

    max_age_s: a track unobserved longer is deleted; min_hits: observations before a track is published
    (tentative tracks die at their first miss); gate_m: largest mean joint distance between a track's
    prediction and a person it may take (widened for the persons and tracks left over, by the time a track
    is unseen: ``reacquire``); merge_m: two tracks observed at once closer than this are one;
    velocity_frames: frames the velocity is averaged over; speed_sigma, floor_m: the distance normalisation
    (``_track_costs``); noise_m: isotropic noise of the feedback predictions; max_unseen_s: a joint unmeasured
    this long is no longer predicted (its confidence fades to 0 over it); motion_sigma_scale: the predictions'
    sigma grows by motion_sigma_scale x speed_sigma[j] per second a joint is unmeasured (the skeleton
    model's motion prior has this covariance); bone_learning: how each track learns its person's bone
    lengths from the triangulated joints (``bone_lengths``), the skeleton model's priors (``bones_for``).
    """

    def __init__(self, max_age_s: float = 1.0, min_hits: int = 3, gate_m: float = 0.5, merge_m: float = 0.1,
                 velocity_frames: int = 3, speed_sigma: np.ndarray = JOINT_SPEED_SIGMA, floor_m: float = 0.05,
                 noise_m: float = 0.12, max_unseen_s: float = 0.5, motion_sigma_scale: float = 1.0,
                 bone_learning: BoneLearning = BoneLearning()):
        if max_age_s <= 0 or min_hits < 1 or gate_m <= 0 or merge_m < 0 or velocity_frames < 1 or floor_m <= 0 \
                or not max_unseen_s > 0 or not motion_sigma_scale >= 0:
            raise ValueError(
                f"tracking parameters max_age_s={max_age_s!r}, min_hits={min_hits!r}, gate_m={gate_m!r}, "
                f"merge_m={merge_m!r}, velocity_frames={velocity_frames!r}, floor_m={floor_m!r}, "
                f"max_unseen_s={max_unseen_s!r}, motion_sigma_scale={motion_sigma_scale!r}: expected positive "
                "values (min_hits and velocity_frames integers >= 1, merge_m and motion_sigma_scale >= 0)")
        self.max_age_ns = int(max_age_s * 1e9)
        self.min_hits = int(min_hits)
        self.gate_m = float(gate_m)
        self.merge_m = float(merge_m)
        self.velocity_frames = int(velocity_frames)
        self.speed_sigma = np.ascontiguousarray(speed_sigma, dtype=np.float64)
        if self.speed_sigma.shape != (NUM_JOINTS,) or not (self.speed_sigma >= 0).all():
            raise ValueError(f"tracking speed_sigma is {self.speed_sigma.tolist()}: expected one sigma >= 0 (m/s) "
                             f"per joint, shape ({NUM_JOINTS},)")
        self.floor_m = float(floor_m)
        self.noise_m = float(noise_m)
        self.max_unseen_ns = int(max_unseen_s * 1e9)
        self.growth_sigma = self.speed_sigma * float(motion_sigma_scale)
        self._now = 0        # the latest frame set's time: a joint's time unmeasured counts up to it
        self.tracks: List[Track] = []
        self._history = History.empty(0, self.velocity_frames + 1)   # row i: self.tracks[i]
        self.bone_learning = bone_learning.checked()
        self._bones = BoneStats.empty(0)                              # row i: self.tracks[i]
        self._next_id = 0
        self._matched: Optional[Tuple[int, Prediction]] = None   # match()'s prediction, for predict_for()

    def predict(self, time_ns: int, published_only: bool = True):
        """(ids (T,), Prediction) of the live tracks (published ones by default) at time_ns."""
        history, tracks = self._history, self.tracks
        if published_only:
            published = np.array([t.published for t in tracks], dtype=bool)
            if not published.all():
                history, tracks = history.select(published), [t for t in tracks if t.published]
        ids = np.array([t.id for t in tracks], dtype=np.int64)
        return ids, self._predict(history, time_ns, self._now, self.noise_m ** 2)

    def predict_for(self, matches: np.ndarray, time_ns: int) -> Prediction:
        """Predictions aligned with the persons of a match() result; conf 0 where a person has no track."""
        matches = np.asarray(matches)
        has = matches >= 0
        if not has.any():
            return Prediction(np.zeros((len(has), NUM_JOINTS, 3)), np.zeros((len(has), NUM_JOINTS, 6)),
                              np.zeros((len(has), NUM_JOINTS)))
        if self._matched is not None and self._matched[0] == time_ns:
            prediction = self._matched[1]
        else:
            prediction = self._predict(self._history, time_ns, time_ns, 0.0)
        if has.all():                   # the usual case: every person has its track
            return Prediction(*(field[matches] for field in prediction))
        out = Prediction(*(np.zeros((len(has),) + field.shape[1:]) for field in prediction))
        for mine, theirs in zip(out, prediction):
            mine[has] = theirs[matches[has]]
        return out

    def match(self, time_ns: int, joints: np.ndarray, conf: np.ndarray) -> np.ndarray:
        """For each person (D, J, 3) the index of its track in self.tracks, or -1 (after dropping tracks
        unobserved for longer than max_age_s)."""
        joints, conf = np.ascontiguousarray(joints, dtype=np.float64), np.ascontiguousarray(conf, dtype=np.float64)
        if joints.shape[1:] != (NUM_JOINTS, 3) or conf.shape != joints.shape[:2]:
            raise ValueError(f"tracker persons: joints {joints.shape}, conf {conf.shape}; expected "
                             f"(D, {NUM_JOINTS}, 3), (D, {NUM_JOINTS})")
        last = self._history.seen
        if len(last) and time_ns - int(last.min()) > self.max_age_ns:
            self._keep(time_ns - last <= self.max_age_ns)
        self._matched = None
        self._now = int(time_ns)
        if not self.tracks or len(joints) == 0:
            return np.full(len(joints), -1, dtype=np.int64)
        mean, grown, predicted_conf, cost, allowed, assigned, unambiguous, reachable = _track_costs(
            *self._history, int(time_ns), self.velocity_frames, self.growth_sigma, self.max_unseen_ns, joints, conf,
            self.speed_sigma, self.floor_m, self.gate_m)
        self._matched = time_ns, Prediction(mean, grown, predicted_conf)
        return reacquire(assigned if unambiguous else match(cost, allowed), cost, reachable)

    def bones_for(self, matches: np.ndarray) -> Optional[BoneLengths]:
        """The learned bone priors of the persons of a match() result (the population's where a person has
        no track), or None when bone learning is off."""
        if not self.bone_learning.enabled:
            return None
        return bone_lengths.estimate(self._bones, matches, self.bone_learning)

    def update(self, time_ns: int, joints: np.ndarray, cov: np.ndarray, conf: np.ndarray,
               matches: Optional[np.ndarray] = None, measured: Optional[np.ndarray] = None,
               triangulated: Optional[Tuple[np.ndarray, np.ndarray]] = None) -> np.ndarray:
        """Take the persons of this frame set (joints (D, J, 3), packed cov (D, J, 6), conf (D, J)); matches
        from match() on the same persons, or None to match here; measured (D, J): the joints this frame set
        measured (default conf > 0; the pipeline passes the triangulation's, so that the skeleton model's
        fill-in of an occluded joint never enters its history); triangulated: the triangulation's joints
        (D, J, 3) and packed covariances (D, J, 6), whose measured joints teach the tracks their bone lengths.
        Returns each person's published id, or -1 (tentative track, or merged into another track)."""
        joints, cov, conf = (np.ascontiguousarray(a, dtype=np.float64) for a in (joints, cov, conf))
        if joints.shape[1:] != (NUM_JOINTS, 3) or cov.shape != joints.shape[:2] + (6,) or conf.shape != joints.shape[:2]:
            raise ValueError(f"tracker persons: joints {joints.shape}, cov {cov.shape}, conf {conf.shape}; "
                             f"expected (D, {NUM_JOINTS}, 3), (D, {NUM_JOINTS}, 6), (D, {NUM_JOINTS})")
        measured = conf > 0 if measured is None else np.asarray(measured, dtype=np.bool_) & (conf > 0)
        if measured.shape != conf.shape:
            raise ValueError(f"tracker measured mask has shape {measured.shape}: expected {conf.shape}")
        if matches is None:
            matches = self.match(time_ns, joints, conf)
        self._matched = None        # the tracks change below
        self._now = int(time_ns)
        if len(matches) != len(joints):
            raise ValueError(f"{len(matches)} matches for {len(joints)} persons: match() the same persons")
        rows = np.asarray(matches).tolist()     # each person's history row; new tracks appended in order
        for d in (d for d, row in enumerate(rows) if row < 0):
            rows[d] = len(self.tracks)
            self.tracks.append(Track(self._next_id))
            self._next_id += 1
        if len(self.tracks) > len(self._history.times):
            self._bones = self._bones.extend(len(self.tracks) - len(self._history.times))
            self._history = self._history.extend(len(self.tracks) - len(self._history.times))
        owners = [self.tracks[r] for r in rows]  # (an IndexError for a match that is no track, before the kernel)
        if triangulated is not None and self.bone_learning.enabled:
            since_s = (int(time_ns) - self._history.seen[rows]) * 1e-9     # a new track: since time 0, share 1
            bone_lengths.observe(self._bones, np.array(rows, dtype=np.int64), triangulated[0], triangulated[1],
                                 measured, np.minimum(since_s / self.bone_learning.sample_s, 1.0))
        _observe(*self._history, np.array(rows, dtype=np.int64), int(time_ns), joints, cov, conf,
                 np.ascontiguousarray(measured))
        for track in owners:
            track.hits += 1
        if len(owners) < len(self.tracks):      # tracks not seen now: the tentative ones die
            published = np.array([t.published for t in self.tracks], dtype=bool)
            self._keep((self._history.seen == time_ns) | published)
        merged = self._merge(owners, joints, conf)
        for track in self.tracks:
            track.published = track.published or track.hits >= self.min_hits
        return np.array([t.id if t.published and not gone else -1 for t, gone in zip(owners, merged)],
                        dtype=np.int64)

    def _keep(self, keep: np.ndarray) -> None:
        """Drop the tracks (and their history rows) where `keep` (T,) is False."""
        if not keep.all():
            self.tracks = [t for t, kept in zip(self.tracks, keep) if kept]
            self._history = self._history.select(keep)
            self._bones = self._bones.select(keep)

    def _merge(self, owners: List[Track], joints: np.ndarray, conf: np.ndarray) -> np.ndarray:
        """Fold tracks that observed persons closer than merge_m into the oldest of them; returns a mask of
        the persons whose track was folded away."""
        gone = np.zeros(len(owners), dtype=bool)
        if len(owners) < 2:
            return gone
        close = mean_joint_distance(joints, conf, joints, conf) < self.merge_m
        close[np.arange(len(owners)), np.arange(len(owners))] = False
        if not close.any():
            return gone
        order = np.argsort([t.id for t in owners])
        for i in order:
            if gone[i]:
                continue
            for k in order:
                if k != i and not gone[k] and close[i, k] and owners[k].id > owners[i].id:
                    gone[k] = True
                    owners[i].hits = max(owners[i].hits, owners[k].hits)
                    owners[i].published = owners[i].published or owners[k].published
        dead = {owners[k].id for k in np.flatnonzero(gone)}
        self._keep(np.array([t.id not in dead for t in self.tracks], dtype=bool))
        return gone

    def _predict(self, history: History, time_ns: int, reference_ns: int, variance: float) -> Prediction:
        """The prediction at time_ns of joints unmeasured up to reference_ns, `variance` (m^2 per axis) on top
        of the motion prior's covariance (noise_m^2 for the feedback, 0 for the skeleton model's prior)."""
        return Prediction(*extrapolate(history.times, history.joints, history.conf, history.cov, int(time_ns),
                                       int(reference_ns), self.velocity_frames, float(variance), self.growth_sigma,
                                       self.max_unseen_ns))
