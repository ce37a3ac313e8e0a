"""Simulated camera + pose net + detector of one sensor: heatmaps rendered from the scene's ground truth with
the errors real top-down pose nets make.

Only the camera and the networks are simulated; the sensor's crop tracker, heatmap post-processing, feedback
fusion and sender are the real ones and consume these outputs as they would a TFLite model's.

Error model (per camera, person and joint; parameters are keyword arguments with the defaults below):
- localisation noise with a standard deviation of ``noise_m + noise_per_m * depth`` metres at the person
  (so it grows with distance), times a per-joint-class factor (wrists and ankles worst), split into a slowly
  varying bias and white noise;
- occlusion by the person's own body or by another person, from depth order: every body part is a capsule
  (segment + radius) and a joint is occluded when a capsule nearer to the camera covers it in the image.
  Occluded joints give weaker, wider peaks, and often (``misplace_self``, ``misplace_other``) the peak is
  misplaced, with only a faint blob at the true place;
- left/right confusion of a joint pair, likelier when the two joints are close in the image (side views);
- missed joints (a peak below the usual 0.3 validity threshold);
- other persons inside a crop leave weaker peaks of their own joints;
- the detector misses heavily occluded persons now and then, jitters boxes and reports occasional false
  persons.
Decisions that real nets make consistently over consecutive frames (bias, misplacement, swaps, misses) follow
smooth random processes of time; per-frame noise comes from ``RandomState([seed, camera, frame, purpose])``,
so any frame can be rendered in any order with the same result.
"""
from typing import NamedTuple, Tuple

import numpy as np
from edgepose.proto.camera import Camera
from edgepose.proto.joints import FLIP, HIP_CENTRE, JOINT_CLASSES, NECK, NUM_JOINTS, VIRTUAL_POINTS
from scipy.special import ndtri

from .rigs import make_rig
from .scene import Scene, simulate

HEATMAP_SIZE = (64, 48)  # rows, columns (stride 4 on a 256x192 input)
# The simulated net's heatmap covariance calibration (sensor config heatmap.cov_scale): its peaks are at least
# 1.5 heatmap px wide (as a net trained on sigma-2 targets), wider than its localisation error, so eq. 2's
# spread overstates the error; measured on the h36m rig, median 2D error / spread sigma = 0.41, i.e. an error
# sigma of 0.35 spread sigmas (a 2D error's median is 1.18 sigma): variance ratio 0.125.
HEATMAP_COV_SCALE = 0.125

def _per_joint(face: float, **classes: float) -> np.ndarray:
    """A value per COCO-17 joint from one for the face and one per joint class of JOINT_CLASSES."""
    values = np.full(NUM_JOINTS, face)
    for name, joints in JOINT_CLASSES.items():
        values[list(joints)] = classes[name]
    return values


# Per-joint factors: localisation noise, the rate of missed joints when visible, and how much an occlusion
# hurts (a net infers hidden hips and shoulders well from the torso, hidden wrists and ankles badly).
_CLASS_NOISE = _per_joint(0.7, shoulders=0.9, elbows=1.15, wrists=1.35, hips=1.1, knees=1.0, ankles=1.5)
_CLASS_MISS = _per_joint(0.02, shoulders=0.005, elbows=0.02, wrists=0.04, hips=0.005, knees=0.015,
                         ankles=0.06)
CLASS_OCCLUSION = _per_joint(0.5, shoulders=0.3, elbows=0.6, wrists=1.0, hips=0.2, knees=0.6, ankles=0.9)
_LEFT = np.array([i for i in range(NUM_JOINTS) if FLIP[i] > i])
_RIGHT = np.array(FLIP)[_LEFT]

# Body capsules over the 17 joints + NECK + HIP_CENTRE: (point a, point b, radius in metres).
_CAPSULES = np.array([
    (NECK, HIP_CENTRE, 0.16), (5, 11, 0.07), (6, 12, 0.07), (5, 6, 0.06), (11, 12, 0.07), (3, 4, 0.09),
    (5, 7, 0.05), (7, 9, 0.045), (6, 8, 0.05), (8, 10, 0.045),
    (11, 13, 0.08), (13, 15, 0.07), (12, 14, 0.08), (14, 16, 0.07),
])
_CAP_A, _CAP_B = _CAPSULES[:, 0].astype(int), _CAPSULES[:, 1].astype(int)
# A joint is never occluded by its own person's capsules that end at it.
_OWN_CAPSULE = (np.arange(NUM_JOINTS)[:, None] == _CAP_A) | (np.arange(NUM_JOINTS)[:, None] == _CAP_B)


class View(NamedTuple):
    """Ground truth of one frame in one camera: pixels (P, 17, 2), depth (P, 17) in metres, masks (P, 17)."""

    pixels: np.ndarray
    depth: np.ndarray
    in_image: np.ndarray
    occluded_self: np.ndarray
    occluded_other: np.ndarray


def _with_virtual(joints: np.ndarray) -> np.ndarray:
    extra = [joints[..., list(VIRTUAL_POINTS[k]), :].mean(axis=-2) for k in (NECK, HIP_CENTRE)]
    return np.concatenate([joints, np.stack(extra, axis=-2)], axis=-2)


def _cover(q: np.ndarray, zq: np.ndarray, a: np.ndarray, b: np.ndarray, za: np.ndarray, zb: np.ndarray,
           radius: np.ndarray, depth_margin_m: float):
    """Joints q (n, J, 2) at depth zq (n, J) against capsules a-b (n, S, 2) at depths za, zb (n, S) with image
    radius (n, S): covered (n, J, S), the capsule's nearest image point (n, J, S, 2) and its depth (n, J, S)."""
    q, a, ab = q[:, :, None, :], a[:, None], (b - a)[:, None]
    s = np.clip(np.sum((q - a) * ab, axis=-1) / np.maximum(np.sum(ab * ab, axis=-1), 1e-9), 0.0, 1.0)
    closest = a + s[..., None] * ab
    near = np.linalg.norm(q - closest, axis=-1) < radius[:, None]
    cover_depth = za[:, None] + s * (zb - za)[:, None]
    covered = near & (cover_depth < zq[..., None] - depth_margin_m) & (za > 0)[:, None] & (zb > 0)[:, None]
    return covered, closest, cover_depth


def occlusions(camera: Camera, joints: np.ndarray, depth_margin_m: float = 0.08):
    """Depth-ordered occlusion of joints (..., P, 17, 3) in `camera`: pixels (..., P, 17, 2), depth (..., P, 17),
    occluded by the own body (..., P, 17), by another person (..., P, 17), and the image point of the nearest
    other person's capsule that covers the joint (..., P, 17, 2; NaN where none does).

    Every body part is a capsule; a joint is occluded where a capsule nearer to the camera by `depth_margin_m`
    covers it in the image. Only person pairs whose image boxes overlap are tested."""
    lead, P = joints.shape[:-3], joints.shape[-3]
    points = _with_virtual(joints.reshape((-1,) + joints.shape[-3:]))
    depth = camera.world_to_camera(points)[..., 2]
    pixels = camera.project(points)
    a, b = pixels[..., _CAP_A, :], pixels[..., _CAP_B, :]  # (T, P, S, 2)
    za, zb = depth[..., _CAP_A], depth[..., _CAP_B]
    radius = camera.K[0, 0] * _CAPSULES[:, 2] / np.maximum((za + zb) / 2.0, 0.1)
    q, zq = pixels[..., :NUM_JOINTS, :], depth[..., :NUM_JOINTS]
    with np.errstate(invalid="ignore"):
        lo_q, hi_q = np.fmin.reduce(q, axis=-2), np.fmax.reduce(q, axis=-2)  # (T, P, 2), NaN-free
        reach = radius[..., None]
        lo_c = np.fmin.reduce(np.fmin(a, b) - reach, axis=-2)
        hi_c = np.fmax.reduce(np.fmax(a, b) + reach, axis=-2)
        overlap = np.all((lo_q[:, :, None] <= hi_c[:, None]) & (lo_c[:, None] <= hi_q[:, :, None]), axis=-1)
    overlap |= np.eye(P, dtype=bool)
    t, p, o = np.nonzero(overlap)  # frame, joints' person, capsules' person
    covered, closest, cover_depth = _cover(q[t, p], zq[t, p], a[t, o], b[t, o], za[t, o], zb[t, o],
                                           radius[t, o], depth_margin_m)
    own = p == o
    shape = (len(points), P, NUM_JOINTS)
    occluded_self = np.zeros(shape, dtype=bool)
    occluded_self[t[own], p[own]] = (covered[own] & ~_OWN_CAPSULE).any(axis=-1)
    nearest = np.where(covered[~own], cover_depth[~own], np.inf)  # (n, J, S)
    pick = np.argmin(nearest, axis=-1)
    row_depth = np.take_along_axis(nearest, pick[..., None], axis=-1)[..., 0]
    row_point = np.take_along_axis(closest[~own], pick[..., None, None], axis=-2)[..., 0, :]
    t, p = t[~own], p[~own]
    best = np.full(shape, np.inf)
    np.minimum.at(best, (t, p), row_depth)
    point = np.full(shape + (2,), np.nan)
    r, j = np.nonzero(np.isfinite(row_depth) & (row_depth == best[t, p]))
    point[t[r], p[r], j] = row_point[r, j]
    out = pixels[..., :NUM_JOINTS, :], zq, occluded_self, np.isfinite(best), point
    return tuple(x.reshape(lead + x.shape[1:]) for x in out)


def observe(camera: Camera, joints: np.ndarray, depth_margin_m: float = 0.08) -> View:
    """Project one frame's joints (P, 17, 3) and find, by depth order, which are occluded and by whom."""
    pixels, z, occluded_self, occluded_other, _ = occlusions(camera, joints, depth_margin_m)
    return View(pixels, z, camera.in_image(pixels) & (z > 0.1), occluded_self, occluded_other)


class _Smooth:
    """Smooth standard-normal random processes of time, a sum of sinusoids per element of `shape`."""

    def __init__(self, rng: np.random.RandomState, shape: Tuple[int, ...], hz: Tuple[float, float],
                 terms: int = 3):
        self.freq = rng.uniform(hz[0], hz[1], shape + (terms,))
        self.phase = rng.uniform(0.0, 2.0 * np.pi, shape + (terms,))
        self.scale = np.sqrt(2.0 / terms)

    def __call__(self, t: float) -> np.ndarray:
        return self.scale * np.sin(2.0 * np.pi * self.freq * t + self.phase).sum(axis=-1)


def _above(process: np.ndarray, probability: np.ndarray) -> np.ndarray:
    """Where a standard-normal process exceeds the quantile that it does with `probability`."""
    return process > ndtri(1.0 - np.clip(probability, 1e-6, 1.0 - 1e-6))


def _gaussians(centres: np.ndarray, sigma: np.ndarray, amplitude: np.ndarray,
               size: Tuple[int, int] = HEATMAP_SIZE) -> np.ndarray:
    """Render isotropic Gaussians: centres (..., 2) x, y in heatmap px -> (..., rows, cols), separably."""
    rows, cols = size
    inv = -0.5 / sigma[..., None] ** 2
    gx = np.exp(inv * (np.arange(cols) - centres[..., 0:1]) ** 2)
    gy = amplitude[..., None] * np.exp(inv * (np.arange(rows) - centres[..., 1:2]) ** 2)
    return gy[..., :, None] * gx[..., None, :]


def _max_per_channel(maps: np.ndarray, crop: np.ndarray, joint: np.ndarray, crops: int) -> np.ndarray:
    """Element-wise maximum of maps (K, rows, cols) into channels (crops, 17, rows, cols) by index pairs.

    Maps that share a channel are applied in rounds (first of each channel, second, ...), so each round is
    one fancy-indexed update without repeated indices."""
    out = np.zeros((crops, NUM_JOINTS) + maps.shape[1:])
    channel = crop * NUM_JOINTS + joint
    order = np.argsort(channel, kind="stable")
    first = np.searchsorted(channel[order], channel[order])
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order)) - first
    for r in range(int(rank.max()) + 1 if len(rank) else 0):
        pick = rank == r
        out[crop[pick], joint[pick]] = np.maximum(out[crop[pick], joint[pick]], maps[pick])
    return out


class SimulatedPoseNet:
    """Camera `camera_index` of a scene: ``heatmaps`` of crops (the pose net), ``detect`` (the detector)."""

    def __init__(self, camera: Camera, scene: Scene, camera_index: int = 0, seed: int = 0,
                 noise_m: float = 0.008, noise_per_m: float = 0.002, bias_share: float = 0.6,
                 misplace_self: float = 0.35, misplace_other: float = 0.35, miss_occluded: float = 0.1,
                 swap_rate: float = 0.004, swap_close: float = 0.12, other_person_peak: float = 0.25,
                 detector_miss: float = 0.03, false_person_rate: float = 0.03):
        self.camera, self.scene, self.camera_index, self.seed = camera, scene, int(camera_index), int(seed)
        self.noise_m, self.noise_per_m, self.bias_share = noise_m, noise_per_m, bias_share
        self.misplace_self, self.misplace_other = misplace_self, misplace_other
        self.miss_occluded = miss_occluded
        self.swap_rate, self.swap_close, self.other_person_peak = swap_rate, swap_close, other_person_peak
        self.detector_miss, self.false_person_rate = detector_miss, false_person_rate
        P = scene.joints.shape[1]
        rng = np.random.RandomState([self.seed, self.camera_index, 0x5E7])
        self._bias = _Smooth(rng, (P, NUM_JOINTS, 2), (0.05, 0.4))
        self._misplace_dir = _Smooth(rng, (P, NUM_JOINTS, 2), (0.05, 0.3))
        self._misplace = _Smooth(rng, (P, NUM_JOINTS), (0.1, 0.6))
        self._miss = _Smooth(rng, (P, NUM_JOINTS), (0.2, 1.0))
        self._swap = _Smooth(rng, (P, len(_LEFT)), (0.1, 0.5))
        self._cache = (-1, None)  # type: Tuple[int, Optional[View]]

    @classmethod
    def from_rig(cls, rig_name: str, camera_index: int, seed: int, persons: int = 3, seconds: float = 60.0,
                 fps: float = 30.0, **error_model) -> "SimulatedPoseNet":
        """The sensor `camera_index` of rig `rig_name` in the scene of `seed`: what a sensor process rebuilds
        from its arguments alone (every process that passes the same values sees the same world)."""
        rig = make_rig(rig_name)
        if not 0 <= camera_index < len(rig.cameras):
            raise ValueError(f"camera index {camera_index} is out of range for rig {rig_name!r} with "
                             f"{len(rig.cameras)} cameras: use 0..{len(rig.cameras) - 1}")
        scene = simulate(rig.area, persons=persons, seconds=seconds, fps=fps, seed=seed)
        return cls(rig.cameras[camera_index], scene, camera_index, seed, **error_model)

    @property
    def frames(self) -> int:
        return len(self.scene.joints)

    def view(self, frame_index: int) -> View:
        """Ground truth of frame `frame_index` in this camera (cached for the latest frame)."""
        if not 0 <= frame_index < self.frames:
            raise IndexError(f"frame {frame_index} is outside the simulated scene's {self.frames} frames: "
                             f"simulate more seconds")
        if self._cache[0] != frame_index:
            self._cache = (frame_index, observe(self.camera, self.scene.joints[frame_index]))
        return self._cache[1]

    def _rng(self, frame_index: int, purpose: int) -> np.random.RandomState:
        return np.random.RandomState([self.seed, self.camera_index, int(frame_index), purpose])

    def _person_heights_px(self, view: View) -> np.ndarray:
        return self.camera.K[1, 1] * 1.7 / np.maximum(np.median(view.depth, axis=1), 0.1)

    def observed_peaks(self, frame_index: int):
        """Where the net puts each person's joint peaks in the image: (pixels (P, 17, 2), amplitude (P, 17),
        sigma (P, 17) in image px, true-place blob amplitude (P, 17)) before cropping."""
        view = self.view(frame_index)
        t = frame_index / self.scene.fps
        rng = self._rng(frame_index, 1)
        P = len(view.depth)
        f = self.camera.K[0, 0]
        metres = (self.noise_m + self.noise_per_m * view.depth) * _CLASS_NOISE
        sigma_px = f * metres / np.maximum(view.depth, 0.1)
        white = np.sqrt(1.0 - self.bias_share ** 2) * rng.standard_normal((P, NUM_JOINTS, 2))
        offset = sigma_px[..., None] * (self.bias_share * self._bias(t) + white)
        occluded = view.occluded_self | view.occluded_other
        hurt = occluded * CLASS_OCCLUSION  # 0 for visible joints
        misplace_p = hurt * np.where(view.occluded_other, self.misplace_other, self.misplace_self)
        misplaced = _above(self._misplace(t), misplace_p)
        height = self._person_heights_px(view)[:, None, None]
        wrong_place = 0.12 * height * np.clip(self._misplace_dir(t), -2.5, 2.5)
        offset = np.where(misplaced[..., None], wrong_place, offset)

        pixels = view.pixels + offset
        gap = np.linalg.norm(view.pixels[:, _LEFT] - view.pixels[:, _RIGHT], axis=-1)
        closeness = np.exp(-(gap / (self.swap_close * height[..., 0])) ** 2)
        swapped = _above(self._swap(t), self.swap_rate + 0.06 * closeness)
        swap = np.arange(NUM_JOINTS)[None].repeat(P, axis=0)
        swap[:, _LEFT] = np.where(swapped, _RIGHT, _LEFT)
        swap[:, _RIGHT] = np.where(swapped, _LEFT, _RIGHT)
        pixels = np.take_along_axis(pixels, swap[..., None], axis=1)

        amplitude = rng.uniform(0.75, 0.95, (P, NUM_JOINTS)) * (1.0 - 0.5 * hurt)
        amplitude = np.where(misplaced, rng.uniform(0.3, 0.6, (P, NUM_JOINTS)), amplitude)
        missed = _above(self._miss(t), _CLASS_MISS + hurt * self.miss_occluded)
        amplitude = np.where(missed, rng.uniform(0.05, 0.2, (P, NUM_JOINTS)), amplitude) * view.in_image
        sigma = np.where(misplaced, 2.0, 1.0 + hurt) * sigma_px
        true_blob = np.where(misplaced, rng.uniform(0.1, 0.25, (P, NUM_JOINTS)), 0.0) * view.in_image
        return pixels, amplitude, sigma, true_blob

    def heatmaps(self, crop_affines: np.ndarray, frame_index: int) -> np.ndarray:
        """Heatmaps (N, 64, 48, 17) float32 for crops given by their image->heatmap affines (N, 2, 3).

        Each crop shows its target person (the one with most joints inside, nearest the crop's centre):
        that person's peaks with the error model, other persons' joints as weaker peaks, low noise around."""
        affines = np.asarray(crop_affines, dtype=np.float64)
        if affines.ndim != 3 or affines.shape[1:] != (2, 3):
            raise ValueError(f"crop affines must have shape (N, 2, 3), got {affines.shape}")
        N = len(affines)
        rows, cols = HEATMAP_SIZE
        out = self._rng(frame_index, 2).uniform(0.0, 0.02, (N, rows, cols, NUM_JOINTS))
        if N == 0:
            return out.astype(np.float32)
        view = self.view(frame_index)
        pixels, amplitude, sigma, true_blob = self.observed_peaks(frame_index)
        linear = affines[:, :, :2]
        scale = np.sqrt(np.abs(np.linalg.det(linear)))  # heatmap px per image px, (N,)

        def to_heatmap(px):  # (P, J, 2) -> (N, P, J, 2)
            return np.einsum("nab,pjb->npja", linear, px) + affines[:, None, None, :, 2]

        true_hm = to_heatmap(view.pixels)
        inside = (view.in_image[None] & (true_hm[..., 0] >= 0) & (true_hm[..., 0] <= cols - 1)
                  & (true_hm[..., 1] >= 0) & (true_hm[..., 1] <= rows - 1))
        centre = np.array([(cols - 1) / 2.0, (rows - 1) / 2.0])
        count = inside.sum(axis=-1)
        centroid = (true_hm * inside[..., None]).sum(axis=2) / np.maximum(count, 1)[..., None]
        off_centre = np.linalg.norm((centroid - centre) / centre, axis=-1)
        score = count / NUM_JOINTS - 0.5 * off_centre
        target = np.argmax(np.where(count >= 5, score, -np.inf), axis=1)  # (N,)
        has_target = count[np.arange(N), target] >= 5

        P = len(view.depth)
        is_target = (np.arange(P)[None] == target[:, None]) & has_target[:, None]  # (N, P)
        peak_amp = np.where(is_target[..., None], amplitude[None],
                            self.other_person_peak * (view.in_image & ~view.occluded_other)[None])
        widen = np.where(is_target, 1.0, 1.5)[..., None] * scale[:, None, None]
        peak_sigma = np.maximum(sigma[None] * widen, 1.5)
        blob_amp = true_blob[None] * is_target[..., None]
        centres = np.concatenate([to_heatmap(pixels), true_hm], axis=1)  # (N, 2P, J, 2): peaks, then blobs
        amp = np.concatenate([peak_amp, blob_amp], axis=1)
        sig = np.concatenate([peak_sigma, np.full(blob_amp.shape, 2.0)], axis=1)
        reach = 3.0 * sig
        near = ((amp > 0) & (centres[..., 0] > -reach) & (centres[..., 0] < cols - 1 + reach)
                & (centres[..., 1] > -reach) & (centres[..., 1] < rows - 1 + reach))
        n, k, j = np.nonzero(near)  # render only the peaks that reach into their crop
        rendered = _max_per_channel(_gaussians(centres[n, k, j], sig[n, k, j], amp[n, k, j]), n, j, N)
        return np.maximum(out, rendered.transpose(0, 2, 3, 1)).astype(np.float32)

    def detect(self, frame_index: int) -> Tuple[np.ndarray, np.ndarray]:
        """Person boxes (M, 4) x0, y0, x1, y1 in image px and scores (M,), like an SSD person detector."""
        view = self.view(frame_index)
        rng = self._rng(frame_index, 3)
        P = len(view.depth)
        w, h = self.camera.size
        visible = view.in_image & ~view.occluded_other
        lo = np.where(view.in_image[..., None], view.pixels, np.inf).min(axis=1)
        hi = np.where(view.in_image[..., None], view.pixels, -np.inf).max(axis=1)
        with np.errstate(invalid="ignore"):   # persons out of view have no box (NaN) and are not kept below
            size = hi - lo
            # Joints span ankles to eyes: the person's box reaches a bit beyond (head top, feet, arms).
            boxes = np.concatenate([lo - [0.08, 0.15] * size, hi + [0.08, 0.05] * size], axis=1)
            boxes = boxes + rng.normal(0.0, 0.04, (P, 4)) * np.tile(size, 2)
        seen = visible.mean(axis=1)
        miss = self.detector_miss + 0.5 * (seen < 0.4)
        keep = (view.in_image.mean(axis=1) > 0.35) & (rng.uniform(size=P) > miss)
        scores = np.clip(0.55 + 0.4 * seen + rng.normal(0.0, 0.04, P), 0.0, 1.0)
        boxes, scores = boxes[keep], scores[keep]
        if rng.uniform() < self.false_person_rate:
            bh = rng.uniform(0.1, 0.4) * h
            x0, y0 = rng.uniform(0, w - 0.4 * bh), rng.uniform(0, h - bh)
            boxes = np.vstack([boxes, [[x0, y0, x0 + 0.4 * bh, y0 + bh]]])
            scores = np.append(scores, rng.uniform(0.5, 0.65))
        boxes = np.clip(boxes, -0.5, [w - 0.5, h - 0.5, w - 0.5, h - 0.5])
        return boxes, scores
