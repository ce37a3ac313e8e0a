"""Each tracked person's own bone lengths, learned from its triangulated joints, as the skeleton model's priors.

The population priors of ``proto.joints.BONES`` (sigmas of 2.5-7 cm) pull a person whose limbs differ from
the mean: with exact detections that pull alone was the backend's whole error (2.35 mm on the large room).
A person's bones do not change, so the tracker learns them:

- per frame, every bone whose two ends were triangulated gives a sample of its squared length,
  |d|^2 - tr(S_d) (d the bone vector, S_d its covariance from the joints' triangulation covariances, a joint
  shared by both ends counted once with its net weight; the trace removes the bias of the squared norm:
  E|d|^2 = L^2 + tr S_d), weighted by the inverse variance of the length along the bone, u^T S_d u;
- the two sides of a bone pair are pooled (people are close to symmetric: the difference is within the
  natural spread below);
- detection errors are correlated over time (0.95 from frame to frame on the Pose2Sim recording), so
  consecutive samples are not independent: a frame adds dt / `sample_s` of its weight (at most one), with
  `sample_s` the time between independent samples;
- the estimate (the square root of the weighted mean, clipped to `ratio_min`..`ratio_max` of the prior)
  is combined with a hierarchical prior, and the graph's sigma adds the natural spread `natural_sigma_m` of
  a keypoint-to-keypoint distance over poses (keypoints are not joint centres).

The hierarchical prior: a person's bones are not independent (tall persons have long limbs), so each length
is L_b = mean_b + sigma_b (rho s + sqrt(1 - rho^2) e_b), with one body-size factor s ~ N(0, 1) per person,
e_b ~ N(0, 1) per bone and rho = `size_loading` (each bone's correlation with the size; two bones correlate
at rho^2) for the limbs and the torso, 0 for the face's keypoint distances (nose, eyes, ears: head size
follows stature weakly, and their short lengths are the noisiest samples, which would tilt s). Every learned
bone is evidence on s; each bone's prior is then mean_b + sigma_b rho E[s], with the residual
sigma_b sqrt(1 - rho^2) plus what is still unknown about s, so a bone seen little (a wrist behind the body)
or for a short time learns from all others. The posterior is exact for these Gaussians: s given every
bone's estimate (the bones' own residuals marginalised), then each bone given s and its estimate. rho = 0
is each bone alone with its population prior.
"""
import math
from typing import NamedTuple

import numpy as np
from edgepose.proto.joints import BONES, FLIP, JOINT_INDEX, NUM_JOINTS, VIRTUAL_POINTS

from .jit import kernel
from .skeleton_model import BoneLengths


class BoneLearning(NamedTuple):
    """Settings (config ``skeleton_model.learn_bones``, ``bone_sigma_m``, ``bone_sample_s``,
    ``bone_size_loading``)."""

    enabled: bool = True
    natural_sigma_m: float = 0.01
    sample_s: float = 1.6
    ratio_min: float = 0.5
    ratio_max: float = 1.8
    size_loading: float = 0.7

    def checked(self) -> "BoneLearning":
        if not (self.natural_sigma_m > 0 and self.sample_s > 0 and 0 < self.ratio_min < self.ratio_max
                and 0 <= self.size_loading < 1):
            raise ValueError(f"bone learning: natural_sigma_m and sample_s must be > 0, 0 < ratio_min < "
                             f"ratio_max and 0 <= size_loading < 1, got {self}")
        return self


def _pairs() -> np.ndarray:
    """Each bone's pooled index: the lower of its own and its mirror image's index in BONES."""
    mirror = {v: v for v in VIRTUAL_POINTS}
    mirror.update(enumerate(FLIP))
    index = {(b.parent, b.child): i for i, b in enumerate(BONES)}
    return np.array([min(i, index.get((mirror[b.parent], mirror[b.child]), i)) for i, b in enumerate(BONES)])


_ENDS = np.zeros((len(VIRTUAL_POINTS) + NUM_JOINTS, 2), dtype=np.int64)   # point -> its two joints (a joint: twice)
_ENDS[:NUM_JOINTS] = np.arange(NUM_JOINTS)[:, None]
for _v, _ab in VIRTUAL_POINTS.items():
    _ENDS[_v] = _ab
PRIOR_LENGTH = np.array([b.length_m for b in BONES])
PRIOR_SIGMA = np.array([b.sigma_m for b in BONES])
PARENTS = np.array([b.parent for b in BONES], dtype=np.int64)
CHILDREN = np.array([b.child for b in BONES], dtype=np.int64)
POOLED = _pairs()
_FACE = [JOINT_INDEX[n] for n in ("nose", "left_eye", "right_eye", "left_ear", "right_ear")]
# 1: the bone follows the body-size factor, 0: a face bone (module docstring)
SIZE_LOADED = np.array([0.0 if b.parent in _FACE and b.child in _FACE else 1.0 for b in BONES])


class BoneStats(NamedTuple):
    """Per track (row) and bone: the summed sample weights (T, B) and weighted squared-length samples (T, B)
    (only the pooled columns, ``POOLED``, are filled)."""

    weight: np.ndarray
    weighted: np.ndarray

    @classmethod
    def empty(cls, tracks: int) -> "BoneStats":
        return cls(np.zeros((tracks, len(BONES))), np.zeros((tracks, len(BONES))))

    def select(self, rows: np.ndarray) -> "BoneStats":
        return BoneStats(self.weight[rows], self.weighted[rows])

    def extend(self, tracks: int) -> "BoneStats":
        return BoneStats(*(np.concatenate([old, np.zeros((tracks, len(BONES)))]) for old in self))


@kernel
def _bone(joints, cov, measured, ends, parent, child, vector, packed) -> bool:
    """One person's bone from point `parent` to point `child` (a joint or a virtual mean of two): its vector
    (3,) and packed covariance (6,) from the joints' (J, 3) and (J, 6), each joint's weight in the difference
    summed first (NECK to a shoulder is half the shoulders' difference: the shared shoulder's errors cancel
    in part); False unless its joints are measured."""
    for e in range(3):
        vector[e] = 0.0
    for e in range(6):
        packed[e] = 0.0
    for i in range(4):
        joint = ends[child, i] if i < 2 else ends[parent, i - 2]
        if not measured[joint]:
            return False
        for e in range(3):
            vector[e] += (0.5 if i < 2 else -0.5) * joints[joint, e]
        first, weight = True, 0.0   # the joint's summed weight, counted at its first entry only
        for k in range(4):
            if (ends[child, k] if k < 2 else ends[parent, k - 2]) == joint:
                first = first and k >= i
                weight += 0.5 if k < 2 else -0.5
        if first:
            for e in range(6):
                packed[e] += weight * weight * cov[joint, e]
    return True


@kernel
def _observe(weight, weighted, rows, joints, cov, measured, parents, children, pooled, ends, share) -> None:
    """Add each observed person's bone samples (module docstring) times `share` to its track's row."""
    v, s = np.empty(3), np.empty(6)
    for d in range(len(rows)):
        r = rows[d]
        for b in range(len(parents)):
            if not _bone(joints[d], cov[d], measured[d], ends, parents[b], children[b], v, s):
                continue
            d0, d1, d2 = v[0], v[1], v[2]
            squared = d0 * d0 + d1 * d1 + d2 * d2
            if not (squared > 0 and np.isfinite(squared)):
                continue
            along = (s[0] * d0 * d0 + s[3] * d1 * d1 + s[5] * d2 * d2
                     + 2.0 * (s[1] * d0 * d1 + s[2] * d0 * d2 + s[4] * d1 * d2)) / squared
            if not along > 0:
                continue
            w = share[d] / along
            weight[r, pooled[b]] += w
            weighted[r, pooled[b]] += w * (squared - (s[0] + s[3] + s[5]))


def observe(stats: BoneStats, rows: np.ndarray, joints: np.ndarray, cov: np.ndarray, measured: np.ndarray,
            share: np.ndarray) -> None:
    """Add the bone samples of persons (D, J, 3) with packed covariances (D, J, 6), measured (D, J), to rows
    (D,) of `stats`, person d's weighted by share[d] (dt / sample_s, at most 1)."""
    _observe(stats.weight, stats.weighted, np.ascontiguousarray(rows, dtype=np.int64),
             np.ascontiguousarray(joints, dtype=np.float64), np.ascontiguousarray(cov, dtype=np.float64),
             np.ascontiguousarray(measured, dtype=np.bool_), PARENTS, CHILDREN, POOLED, _ENDS,
             np.ascontiguousarray(share, dtype=np.float64))


def estimate(stats: BoneStats, rows: np.ndarray, settings: BoneLearning) -> BoneLengths:
    """The bone priors for the skeleton model of the tracks at rows (P,) of `stats` (-1: no track, the
    population prior): the learned lengths combined with the hierarchical prior, sigma including the natural
    spread (module docstring)."""
    length, sigma = _estimate(stats.weight, stats.weighted, np.ascontiguousarray(rows, dtype=np.int64), POOLED,
                              PRIOR_LENGTH, PRIOR_SIGMA, float(settings.natural_sigma_m) ** 2,
                              float(settings.ratio_min), float(settings.ratio_max),
                              settings.size_loading * SIZE_LOADED)
    return BoneLengths(length, sigma)


@kernel
def _estimate(weight, weighted, rows, pooled, prior_length, prior_sigma, natural2, ratio_min, ratio_max, loading):
    """``estimate`` row by row (a dozen numpy passes over tiny arrays otherwise, per frame set): the size
    factor's posterior from the pooled bones, then each bone's."""
    B = len(prior_length)
    length, sigma = np.empty((len(rows), B)), np.empty((len(rows), B))
    learned, w = np.empty(B), np.zeros(B)
    for p in range(len(rows)):
        size_info, size_sum = 1.0, 0.0
        for b in range(B):
            w[b], learned[b] = 0.0, prior_length[b]
            k = pooled[b]
            if rows[p] >= 0 and weight[rows[p], k] > 0:
                w[b] = weight[rows[p], k]
                lo, hi = ratio_min * prior_length[b], ratio_max * prior_length[b]
                learned[b] = math.sqrt(min(max(weighted[rows[p], k] / w[b], lo * lo), hi * hi))
            if k == b and w[b] > 0:   # each pooled bone once: its estimate's evidence on the size factor
                a, r2 = loading[b] * prior_sigma[b], (1.0 - loading[b] * loading[b]) * prior_sigma[b] ** 2
                gain = w[b] / (r2 * w[b] + 1.0)     # 1 / (r2 + 1 / w)
                size_info += a * a * gain
                size_sum += a * gain * (learned[b] - prior_length[b])
        size_mean, size_var = size_sum / size_info, 1.0 / size_info
        for b in range(B):
            a, r2 = loading[b] * prior_sigma[b], (1.0 - loading[b] * loading[b]) * prior_sigma[b] ** 2
            info = 1.0 / r2 + w[b]
            length[p, b] = ((prior_length[b] + a * size_mean) / r2 + learned[b] * w[b]) / info
            spread = a / (r2 * info)            # d length / d size
            sigma[p, b] = math.sqrt(1.0 / info + spread * spread * size_var + natural2)
    return length, sigma
