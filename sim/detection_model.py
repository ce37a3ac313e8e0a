"""Realistic 2D detections of a bottom-up (OpenPose) or top-down (HRNet) detector, from the simulator's truth.

Per camera and frame, COCO-17 keypoints (u, v, confidence) of every person, with the failure modes of real
detectors: pixel noise that scales with the person's size in the image, grows as the confidence falls and
stops shrinking below the net's input size (so the metric error grows with depth); confidence that drops
for small persons; gross misplacements; depth-ordered occlusion by the own body and by other persons
(occluded joints lose confidence, are missed, or are taken from the occluder); left/right swaps of limb
pairs and whole-body flips; missing joints and persons; false-positive persons; image-boundary truncation.
Every rate and scale is a field of `DetectionErrors`.

Real detector errors are slow: on the Pose2Sim recording the frame-to-frame correlation of a joint's error
is 0.95 at 60 fps. So the noise is mostly a per-view, per-joint bias that drifts (an AR(1) process with
`correlation_s`), and every event (miss, swap, misplacement, ...) is an AR(1) Gaussian process above the
quantile of its rate: the long-run share of frames with the event is the configured rate, in runs.

Where the defaults come from (``tools/measure-detection-errors.py``: each joint of each view against the
leave-one-out robust triangulation of the other views; height = vertical extent of the detected joints):
- Pose2Sim demo, OpenPose BODY_25B, 4 views x 100 frames at 60 fps, one person 405..820 px tall: residual
  sigma per axis 0.023 / 0.029 / 0.023 / 0.030 x height at confidence 0.7-0.85 / 0.5-0.7 / 0.3-0.5 / < 0.3
  (gross errors left out); gross errors (> 8 % of the height) on 7.6 % / 5.6 % / 12 % / 19 % of joints, 7.5 %
  of all; left/right swaps 0.33 % of pair observations; face joints missing 19.5 % of the time, body joints
  0.1 % (self-occluded joints are inferred, not dropped); confidence 0.63 +- 0.07 on the body, 0.43 on the
  face; error correlation 0.95 / 0.92 / 0.87 at lags of 1 / 2 / 4 frames (about 98 % of the variance drifts,
  correlation time about 0.8 s); a second, low-confidence person (mean 0.40) in 0.50 of the view-frames
  (a bystander or a false positive: `false_positive_rate` takes a fifth of it).
- Shelf, HRNet (mmpose fixture), 15 view-frames, 3.9 persons per view: persons taller than 350 px have a
  mean confidence of 0.9, 150 px 0.37-0.40, 46-49 px 0.14-0.15 (`conf_half_size_px` = 130: confidence
  halves at 130 px); 8.4 % of joints below 0.3.
- Not measurable there (one person, or three frames) and set from the detectors' design: `min_size_px`
  (a top-down net sees every person at its input height, 256 px for HRNet: a smaller person is upsampled,
  so its pixel error stops shrinking; OpenPose at its default 368-px net height has heatmap cells of 23 image
  px on a 1080-p image, alike), the effects of occlusion by other persons and the missed-person rates.
- Check: the same analysis of these defaults simulated on the Pose2Sim cameras (`edgepose sim detections
  --calibration .cache/pose2sim/calibration/Calib_qualisys.toml --area=-2.3,-1,0.5,1 --persons 1
  --seconds 1.67 --fps 60`, seeds 2, 4, 6, 7; persons 706-786 px): sigma 0.028 / 0.025 / 0.021 x height at
  confidence 0.3-0.5 / 0.5-0.7 / 0.7-0.85 (seed 2), gross 4.8-9.9 % of all joints, swaps 0.11-1.2 % of pairs,
  face joints missing 6-19 %, error correlation 0.89-0.93 at lag 1.
"""
import numbers
from dataclasses import asdict, dataclass, fields
from typing import List, NamedTuple, Tuple

import numpy as np
from edgepose.proto.camera import Camera
from edgepose.proto.joints import FLIP, JOINT_INDEX, NUM_JOINTS
from scipy.signal import lfilter
from scipy.special import ndtri

from .scene import Scene
from .sensor_model import CLASS_OCCLUSION, occlusions

FACE = np.arange(5)
# Limb pairs that swap together (left joints; the right ones are their FLIP): face, shoulders, arms, hips, legs.
SWAP_GROUPS = (("left_eye", "left_ear"), ("left_shoulder",), ("left_elbow", "left_wrist"), ("left_hip",),
               ("left_knee", "left_ankle"))
_GROUP_OF = np.full(NUM_JOINTS, -1)
for _g, _names in enumerate(SWAP_GROUPS):
    for _name in _names:
        _GROUP_OF[JOINT_INDEX[_name]] = _GROUP_OF[FLIP[JOINT_INDEX[_name]]] = _g


@dataclass(frozen=True)
class DetectionErrors:
    """Error model of the simulated 2D detector (module docstring: where the defaults come from).

    Sizes are relative to the person's height in the image (`size_px`: the vertical extent of the person's
    joints, as measured on the real detections); rates are long-run shares of (view, frame) samples."""

    sigma_rel: float = 0.011          # pixel sigma per axis / size at confidence 1
    sigma_conf_gain: float = 1.0      # sigma x (1 + gain x (1 - confidence))
    min_size_px: float = 256.0        # sigma scales with hypot(size, min_size_px): the net's input height
    bias_share: float = 0.98          # share of the noise variance that drifts slowly (per view and joint)
    correlation_s: float = 0.8        # correlation time of the drift and of every event process
    conf_peak: float = 0.75           # confidence of a visible body joint of a large person
    face_conf: float = 0.7            # face joints' confidence relative to the body's
    conf_sd: float = 0.08             # spread of the confidence (slow, as the errors)
    conf_half_size_px: float = 130.0  # person size at which the confidence halves
    conf_min: float = 0.05            # joints below this confidence are not reported (conf 0)
    gross_rate: float = 0.01          # misplaced joints (a wrong peak) at high confidence ...
    gross_slope: float = 0.2          # ... plus this per unit of confidence below gross_knee
    gross_knee: float = 0.8
    gross_scale: float = 0.1          # misplacement sigma per axis / size
    self_occlusion_conf: float = 0.6  # confidence factor of a wrist hidden by its own body (less for
    other_occlusion_conf: float = 0.4  # ... joints a net infers well: sensor_model.CLASS_OCCLUSION); by others
    occluder_pull_rate: float = 0.5   # a joint hidden by another person is taken from the occluder
    occluded_miss_rate: float = 0.2   # a wrist hidden by another person (not pulled) is not reported
    miss_rate: float = 0.01           # a body joint is not reported
    face_miss_rate: float = 0.15      # a face joint is not reported (besides occlusion by the head)
    swap_rate: float = 0.002          # a limb pair group (SWAP_GROUPS) swaps left and right ...
    swap_side_rate: float = 0.01      # ... plus this times closeness (pair close in the image: side views)
    flip_rate: float = 0.001          # the whole person is mirrored (back views)
    person_miss_rate: float = 0.02    # a person is not detected
    occluded_person_miss_rate: float = 0.5  # ... plus this when under 30 % of its joints are unhidden
    min_joints: int = 4               # a person with fewer reported joints is not reported
    false_positive_rate: float = 0.1  # false persons per view-frame (long-run mean)
    false_positive_s: float = 1.0     # mean duration of a false person (static: posters, reflections)
    false_positive_conf: float = 0.35  # their mean joint confidence

    def __post_init__(self):
        for f in fields(self):
            value = getattr(self, f.name)
            if isinstance(value, bool) or not isinstance(value, numbers.Real) or not np.isfinite(value) or value < 0:
                raise ValueError(f"detection error {f.name} = {value!r}: must be a finite number >= 0")
            if (f.name.endswith("_rate") or f.name in ("bias_share", "conf_min")) and value > 1:
                raise ValueError(f"detection error {f.name} = {value!r}: a rate or share must be <= 1")
        if self.correlation_s <= 0 or self.false_positive_s <= 0:
            raise ValueError("detection errors correlation_s and false_positive_s must be > 0, got "
                             f"{self.correlation_s!r}, {self.false_positive_s!r}")

    @classmethod
    def clean(cls) -> "DetectionErrors":
        """No errors: exact projections with confidence 1 (truncation at the image border stays)."""
        zero = {f.name: 0.0 for f in fields(cls) if f.name.endswith("_rate") or f.name.startswith(
            ("sigma", "gross", "conf_sd", "conf_half"))}
        return cls(**dict(zero, conf_peak=1.0, face_conf=1.0, self_occlusion_conf=1.0, other_occlusion_conf=1.0,
                          bias_share=0.0, conf_min=0.0))

    @classmethod
    def from_dict(cls, values: dict, source: str = "detection errors") -> "DetectionErrors":
        """Defaults overridden by `values` (field -> number); unknown fields are refused by name."""
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(values) - known)
        if unknown:
            raise ValueError(f"{source}: unknown detection error field(s) {unknown}: use {sorted(known)}")
        try:
            return cls(**values)
        except ValueError as error:
            raise ValueError(f"{source}: {error}") from None

    def to_dict(self) -> dict:
        return asdict(self)


class CameraDetections(NamedTuple):
    """One camera's detections over a scene: keypoints (T, N, 17, 3) u, v, conf (conf 0 = not reported;
    u, v 0 there as OpenPose writes them), reported (T, N) and truth (T, N), the scene person each slot
    shows or -1 for a false positive. Slots are in random order per frame, as a detector's output."""

    keypoints: np.ndarray
    reported: np.ndarray
    truth: np.ndarray

    def frame(self, t: int) -> np.ndarray:
        """Keypoints (n, 17, 3) of the persons reported in frame `t`."""
        return self.keypoints[t][self.reported[t]]


class ErrorTruth(NamedTuple):
    """What the simulator knows about one camera's detections of the scene's persons, per (T, P, 17) in scene
    person order (not the detector's shuffled slots), for each reported joint (after any swap): the pixel
    sigma per axis of its noise (drift + white; the share `bias_share` of its variance drifts), whether it
    was grossly misplaced, taken from an occluder, or swapped left/right (read from its FLIP partner), and
    the true pixel position of the joint it claims to be. For oracle estimators and error analysis."""

    sigma_px: np.ndarray
    gross: np.ndarray
    pulled: np.ndarray
    swapped: np.ndarray
    pixels: np.ndarray   # (T, P, 17, 2)

    @property
    def outlier(self) -> np.ndarray:
        """Joints whose error is not the Gaussian model's: misplaced, pulled or swapped."""
        return self.gross | self.pulled | self.swapped


def _ar1(rng: np.random.RandomState, frames: int, shape: tuple, fps: float, correlation_s: float) -> np.ndarray:
    """Stationary standard-normal AR(1) processes (frames, *shape) with correlation exp(-dt / correlation_s)."""
    a = np.exp(-1.0 / (fps * correlation_s))
    e = rng.standard_normal((frames,) + tuple(shape))
    e[0] /= np.sqrt(1.0 - a * a)  # start in the stationary distribution
    return lfilter([np.sqrt(1.0 - a * a)], [1.0, -a], e, axis=0)


def _events(process: np.ndarray, rate) -> np.ndarray:
    """Where a standard-normal process is above the quantile it exceeds with probability `rate`."""
    rate = np.asarray(rate, dtype=np.float64)
    return (rate >= 1.0) | ((rate > 0.0) & (process > ndtri(1.0 - np.clip(rate, 1e-12, 1.0 - 1e-12))))


def person_size_px(camera: Camera, joints: np.ndarray) -> np.ndarray:
    """Vertical image extent (..., P) of persons (..., P, 17, 3): focal length x height span / median depth."""
    depth = np.median(camera.world_to_camera(joints)[..., 2], axis=-1)
    span = joints[..., 2].max(axis=-1) - joints[..., 2].min(axis=-1)
    return camera.K[1, 1] * span / np.maximum(depth, 0.1)


def _geometry(camera: Camera, joints: np.ndarray, chunk_elements: int = 2_000_000):
    """`occlusions` over all frames in chunks that keep the (T, P, 17, P, 14) arrays small."""
    T, P = joints.shape[:2]
    step = max(1, chunk_elements // (P * P * NUM_JOINTS * 14))
    parts = [occlusions(camera, joints[i:i + step]) for i in range(0, T, step)]
    return [np.concatenate(p) for p in zip(*parts)]


def _hidden_factor(factor: float) -> np.ndarray:
    """Confidence factor per joint of a hidden joint: `factor` for wrists, nearer 1 for the joints a net
    infers well from the body (sensor_model.CLASS_OCCLUSION: hips, shoulders)."""
    return 1.0 - (1.0 - factor) * CLASS_OCCLUSION


def _swap_permutation(swapped: np.ndarray) -> np.ndarray:
    """Joint index (T, P, 17) to read each joint from, given swapped groups (T, P, G)."""
    own = np.broadcast_to(np.arange(NUM_JOINTS), swapped.shape[:2] + (NUM_JOINTS,))
    grouped = _GROUP_OF >= 0
    flip = np.zeros(own.shape, dtype=bool)
    flip[..., grouped] = swapped[..., _GROUP_OF[grouped]]
    return np.where(flip, np.asarray(FLIP), own)


def _false_positives(camera: Camera, scene: Scene, errors: DetectionErrors, rng: np.random.RandomState):
    """Static false persons: keypoints (T, K, 17, 3) and alive (T, K) for K tracks over the scene.

    Each is a pose of the scene (a random person and frame) put at a random place and heading on the floor
    around the area (at most half the area's size outside it) where this camera sees it, and only there."""
    T = len(scene.joints)
    mean_frames = max(errors.false_positive_s * scene.fps, 1.0)
    K = rng.poisson(errors.false_positive_rate * (T + mean_frames) / mean_frames)
    start = rng.uniform(-mean_frames, T, K)
    length = 1.0 + rng.exponential(mean_frames - 1.0, K)  # at least a frame, mean_frames on average
    t = np.arange(T)[:, None]
    alive = (t >= start) & (t < start + length)
    poses = scene.joints[rng.randint(0, T, K), rng.randint(0, scene.joints.shape[1], K)][:, None]  # (K, 1, 17, 3)
    x0, y0, x1, y1 = scene.area
    tries = (K, 8)  # candidate places per track: the first where the person is mostly in the image is taken
    centre = np.stack([rng.uniform(1.5 * x0 - 0.5 * x1, 1.5 * x1 - 0.5 * x0, tries),
                       rng.uniform(1.5 * y0 - 0.5 * y1, 1.5 * y1 - 0.5 * y0, tries)], axis=-1)
    turn = rng.uniform(-np.pi, np.pi, tries)
    c, s = np.cos(turn)[..., None], np.sin(turn)[..., None]
    rel = poses[..., :2] - poses[..., :2].mean(axis=-2, keepdims=True)
    xy = np.stack([c * rel[..., 0] - s * rel[..., 1], s * rel[..., 0] + c * rel[..., 1]], axis=-1)
    placed = np.concatenate([xy + centre[..., None, :], np.broadcast_to(poses[..., 2:], xy.shape[:-1] + (1,))],
                            axis=-1)
    seen = (camera.in_front(placed) & camera.in_image(camera.project(placed))).mean(axis=-1) >= 0.7
    placed = placed[np.arange(K), np.argmax(seen, axis=1)]
    uv = camera.project(placed)
    size = person_size_px(camera, placed)[:, None, None]
    ok = camera.in_front(placed) & camera.in_image(uv)
    noise = errors.sigma_rel * np.hypot(size, errors.min_size_px) * rng.standard_normal((T, K, NUM_JOINTS, 2))
    conf = errors.false_positive_conf * rng.uniform(0.5, 1.5, (T, K, NUM_JOINTS))
    conf = np.where(ok & (rng.uniform(size=(T, K, NUM_JOINTS)) > 0.3), np.clip(conf, 0.0, 1.0), 0.0)
    keypoints = np.concatenate([uv + noise, conf[..., None]], axis=-1)
    return keypoints, alive


def simulate_camera(camera: Camera, scene: Scene, errors: DetectionErrors, seed: int,
                    camera_index: int) -> CameraDetections:
    """The detections of one camera over the whole scene, vectorised over frames, persons and joints."""
    return simulate_camera_with_truth(camera, scene, errors, seed, camera_index)[0]


def simulate_camera_with_truth(camera: Camera, scene: Scene, errors: DetectionErrors, seed: int,
                               camera_index: int) -> Tuple[CameraDetections, ErrorTruth]:
    """``simulate_camera``'s detections and their ``ErrorTruth`` (the same detections, bit for bit)."""
    rng = np.random.RandomState([int(seed), int(camera_index), 0xDE7])
    joints = scene.joints
    T, P = joints.shape[:2]
    e = errors

    def slow(*shape):
        return _ar1(rng, T, (P,) + shape, scene.fps, e.correlation_s)

    pixels, depth, hidden_self, hidden_other, occluder_px = _geometry(camera, joints)
    size = person_size_px(camera, joints)[..., None]  # (T, P, 1)
    in_view = camera.in_image(pixels) & (depth > 0.1)

    is_face = np.isin(np.arange(NUM_JOINTS), FACE)
    size_factor = 1.0 / (1.0 + (e.conf_half_size_px / size) ** 2)
    conf = e.conf_peak * np.where(is_face, e.face_conf, 1.0) * size_factor + e.conf_sd * slow(NUM_JOINTS)
    visible_conf = np.clip(conf * np.where(hidden_self, _hidden_factor(e.self_occlusion_conf), 1.0), 0.0, 1.0)
    conf = np.clip(visible_conf * np.where(hidden_other, _hidden_factor(e.other_occlusion_conf), 1.0), 0.0, 1.0)

    sigma = e.sigma_rel * (1.0 + e.sigma_conf_gain * (1.0 - conf)) * np.hypot(size, e.min_size_px)
    drift = np.sqrt(e.bias_share) * slow(NUM_JOINTS, 2)
    white = np.sqrt(1.0 - e.bias_share) * rng.standard_normal((T, P, NUM_JOINTS, 2))
    uv = pixels + sigma[..., None] * (drift + white)

    gross = _events(slow(NUM_JOINTS), e.gross_rate + e.gross_slope * np.clip(e.gross_knee - conf, 0.0, None))
    uv = np.where(gross[..., None], uv + e.gross_scale * size[..., None] * slow(NUM_JOINTS, 2), uv)

    # A joint hidden by another person is often the occluder's own joint there: confident and wrong.
    pulled = hidden_other & _events(slow(NUM_JOINTS), e.occluder_pull_rate)
    uv = np.where(pulled[..., None], np.nan_to_num(occluder_px) + (uv - pixels), uv)
    conf = np.where(pulled, visible_conf, conf)
    # Self-occluded joints are inferred from the body (OpenPose misses 0.1 % of body joints of a lone person).
    missed_hidden = hidden_other & ~pulled & _events(slow(NUM_JOINTS), e.occluded_miss_rate * CLASS_OCCLUSION)
    missed = missed_hidden | _events(slow(NUM_JOINTS), np.where(is_face, e.face_miss_rate, e.miss_rate))
    conf = np.where(missed, 0.0, conf)

    pair_gap = np.linalg.norm(pixels - pixels[..., list(FLIP), :], axis=-1)  # (T, P, 17)
    firsts = [JOINT_INDEX[names[0]] for names in SWAP_GROUPS]
    closeness = np.exp(-(pair_gap[..., firsts] / (0.12 * size)) ** 2)
    swapped = _events(slow(len(SWAP_GROUPS)), e.swap_rate + e.swap_side_rate * closeness)
    swapped ^= _events(slow(1), e.flip_rate)
    order = _swap_permutation(swapped)
    truth_of = ErrorTruth(*(np.take_along_axis(a, order, axis=2) for a in (sigma, gross, pulled)),
                          order != np.arange(NUM_JOINTS), pixels)
    uv = np.take_along_axis(uv, order[..., None], axis=2)
    conf = np.take_along_axis(conf, order, axis=2)
    shown = np.take_along_axis(in_view, order, axis=2) & camera.in_image(uv)
    conf = np.where(shown & (conf >= max(e.conf_min, 1e-9)), conf, 0.0)

    unhidden = (in_view & ~hidden_other).mean(axis=-1)
    miss_person = _events(slow(), e.person_miss_rate + e.occluded_person_miss_rate * (unhidden < 0.3))
    reported = ((conf > 0).sum(axis=-1) >= e.min_joints) & ~miss_person

    fp, fp_alive = _false_positives(camera, scene, e, rng)
    fp_reported = fp_alive & ((fp[..., 2] > 0).sum(axis=-1) >= e.min_joints)
    keypoints = np.concatenate([np.concatenate([uv, conf[..., None]], axis=-1), fp], axis=1)
    keypoints[..., :2] *= keypoints[..., 2:] > 0
    reported = np.concatenate([reported, fp_reported], axis=1)
    truth = np.broadcast_to(np.concatenate([np.arange(P), np.full(fp.shape[1], -1)]), reported.shape)
    shuffle = np.argsort(rng.uniform(size=reported.shape), axis=1)
    return (CameraDetections(np.take_along_axis(keypoints, shuffle[..., None, None], axis=1),
                             np.take_along_axis(reported, shuffle, axis=1),
                             np.take_along_axis(truth, shuffle, axis=1)), truth_of)


def simulate_detections(cameras, scene: Scene, errors: DetectionErrors = DetectionErrors(),
                        seed: int = 0) -> List[CameraDetections]:
    """Detections of every camera of a rig (a CameraRig or a list of Camera) over `scene`; deterministic in
    `seed` and independent per camera."""
    return [simulate_camera(cam, scene, errors, seed, i) for i, cam in enumerate(cameras)]
