"""Scene simulator: persons with their own body sizes walking, turning, crouching and reaching in an area.

The ground truth is COCO-17 joints in metres in a world frame with z up and the floor at z = 0. A body is a
forward-kinematics model over the bones of ``edgepose.proto.joints.BONES`` with one length per bone pair
(left = right, so NECK and HIP_CENTRE stay the midpoints of shoulders and hips) and a few joint angles;
the kinematics are vectorised over time and persons. Only the steering (where each person walks next) is
stepped frame by frame, vectorised over persons, because it reacts to arrivals and to the other persons.
Everything is drawn from one ``np.random.RandomState(seed)``: the same arguments give the same scene.
"""
import zipfile
from dataclasses import dataclass
from typing import NamedTuple, Tuple

import numpy as np
from edgepose.proto.joints import BONES, HIP_CENTRE, JOINT_INDEX, NECK, NUM_JOINTS

Area = Tuple[float, float, float, float]  # x0, y0, x1, y1 in metres

ANKLE_HEIGHT_M = 0.08
_J = JOINT_INDEX
_SIDES = ("left", "right")
_SIGN = np.array([1.0, -1.0])  # +1 = person's left, -1 = person's right


def _bone_index(parent: int, child: int) -> int:
    return next(i for i, b in enumerate(BONES) if (b.parent, b.child) == (parent, child))


# Index in BONES of each length the body model uses, per side (left, right) where the bone has two sides.
_LIMBS = {
    "hip": [_bone_index(HIP_CENTRE, _J[s + "_hip"]) for s in _SIDES],
    "thigh": [_bone_index(_J[s + "_hip"], _J[s + "_knee"]) for s in _SIDES],
    "shin": [_bone_index(_J[s + "_knee"], _J[s + "_ankle"]) for s in _SIDES],
    "clavicle": [_bone_index(NECK, _J[s + "_shoulder"]) for s in _SIDES],
    "upper_arm": [_bone_index(_J[s + "_shoulder"], _J[s + "_elbow"]) for s in _SIDES],
    "forearm": [_bone_index(_J[s + "_elbow"], _J[s + "_wrist"]) for s in _SIDES],
    "eye": [_bone_index(_J["nose"], _J[s + "_eye"]) for s in _SIDES],
    "ear": [_bone_index(_J[s + "_eye"], _J[s + "_ear"]) for s in _SIDES],
}
_NECK_NOSE = _bone_index(NECK, _J["nose"])
_SPINE = _bone_index(HIP_CENTRE, NECK)


def draw_bone_lengths(persons: int, rng: np.random.RandomState, size_weight: float = 0.7) -> np.ndarray:
    """Bone lengths (persons, len(BONES)) in metres drawn around the priors of BONES.

    Each length is mean + sigma * z with z a mix of one body-size factor per person (weight `size_weight`)
    and a per-bone factor, so tall persons have long limbs; z is clipped to +-2 and lengths to at least half
    the mean and at most 1.5 times it. The two sides of a bone pair share one draw."""
    means = np.array([b.length_m for b in BONES])
    sigmas = np.array([b.sigma_m for b in BONES])
    size = rng.standard_normal((persons, 1))
    own = rng.standard_normal((persons, len(BONES)))
    for left, right in _LIMBS.values():
        own[:, right] = own[:, left]
    z = np.clip(size_weight * size + np.sqrt(1.0 - size_weight ** 2) * own, -2.0, 2.0)
    return np.clip(means + sigmas * z, 0.5 * means, 1.5 * means)


class BodyAngles(NamedTuple):
    """Joint angles in radians, each (T, P) or (T, P, 2) for (left, right); positive = forward/flexed."""

    lean: np.ndarray            # torso pitch forward from vertical
    hip_flex: np.ndarray        # thigh forward from vertical, (T, P, 2)
    knee_flex: np.ndarray       # shin backward relative to the thigh, (T, P, 2)
    shoulder_flex: np.ndarray   # upper arm forward from hanging, (T, P, 2)
    shoulder_abd: np.ndarray    # upper arm out sideways, (T, P, 2)
    elbow_flex: np.ndarray      # forearm forward relative to the upper arm, (T, P, 2)
    head_yaw: np.ndarray        # head turned left from the body's heading
    head_pitch: np.ndarray      # head bent down


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _plane(down: np.ndarray, forward: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """Unit vectors (..., 3) at `angle` from `down` toward `forward` (angle (...,), vectors (..., 3))."""
    return down * np.cos(angle)[..., None] + forward * np.sin(angle)[..., None]


def forward_kinematics(lengths: np.ndarray, root_xy: np.ndarray, yaw: np.ndarray,
                       angles: BodyAngles) -> np.ndarray:
    """COCO-17 joints (T, P, 17, 3) from bone lengths (P, len(BONES)), hip-centre floor position
    root_xy (T, P, 2), heading yaw (T, P) and joint angles.

    The hip centre's height puts the lower (stance) ankle at ANKLE_HEIGHT_M above the floor."""
    T, P = yaw.shape
    L = {k: lengths[:, v][None, :, :, None] for k, v in _LIMBS.items()}  # (1, P, 2, 1)
    up = np.broadcast_to(np.array([0.0, 0.0, 1.0]), (T, P, 3))
    fwd = np.stack([np.cos(yaw), np.sin(yaw), np.zeros_like(yaw)], axis=-1)
    left = np.stack([-np.sin(yaw), np.cos(yaw), np.zeros_like(yaw)], axis=-1)
    side = _SIGN[:, None] * left[:, :, None, :]  # (T, P, 2, 3) outward per side
    up2, fwd2 = up[:, :, None, :], fwd[:, :, None, :]

    thigh = _plane(-up2, fwd2, angles.hip_flex)
    shin = _plane(-up2, fwd2, angles.hip_flex - angles.knee_flex)
    leg_drop = -(L["thigh"] * thigh + L["shin"] * shin)[..., 2]  # (T, P, 2) vertical hip-to-ankle extent
    height = ANKLE_HEIGHT_M + leg_drop.max(axis=-1)
    hip_centre = np.concatenate([root_xy, height[..., None]], axis=-1)
    hips = hip_centre[:, :, None, :] + L["hip"] * side
    knees = hips + L["thigh"] * thigh
    ankles = knees + L["shin"] * shin

    torso_up = _plane(up, fwd, angles.lean)
    torso_fwd = _plane(fwd, -up, angles.lean)
    neck = hip_centre + lengths[None, :, _SPINE, None] * torso_up
    shoulders = neck[:, :, None, :] + L["clavicle"] * side
    hang = _plane(-torso_up[:, :, None, :], side, angles.shoulder_abd)  # arm hanging, abducted
    upper = _plane(hang, torso_fwd[:, :, None, :], angles.shoulder_flex)
    lower = _plane(hang, torso_fwd[:, :, None, :], angles.shoulder_flex + angles.elbow_flex)
    elbows = shoulders + L["upper_arm"] * upper
    wrists = elbows + L["forearm"] * lower

    head_fwd = _plane(fwd, left, angles.head_yaw)
    head_left = _plane(left, -fwd, angles.head_yaw)
    nose = neck + lengths[None, :, _NECK_NOSE, None] * _plane(up, head_fwd, 0.45 + angles.head_pitch)
    head_side = _SIGN[:, None] * head_left[:, :, None, :]
    head_fwd2 = head_fwd[:, :, None, :]
    eyes = nose[:, :, None, :] + L["eye"] * _unit(0.55 * head_side + 0.45 * up2 - 0.6 * head_fwd2)
    ears = eyes + L["ear"] * _unit(0.45 * head_side - 0.85 * head_fwd2 - 0.1 * up2)

    joints = np.empty((T, P, NUM_JOINTS, 3))
    joints[:, :, _J["nose"]] = nose
    for part, values in (("eye", eyes), ("ear", ears), ("shoulder", shoulders), ("elbow", elbows),
                         ("wrist", wrists), ("hip", hips), ("knee", knees), ("ankle", ankles)):
        joints[:, :, [_J["left_" + part], _J["right_" + part]]] = values
    return joints


class Motion(NamedTuple):
    """Per-frame steering state (T, P): floor position (T, P, 2), heading, gait phase and amplitude,
    crouch level and reach level per arm (T, P, 2), head yaw."""

    root_xy: np.ndarray
    yaw: np.ndarray
    phase: np.ndarray
    gait: np.ndarray
    crouch: np.ndarray
    reach: np.ndarray
    head_yaw: np.ndarray


def _wrap(angle: np.ndarray) -> np.ndarray:
    return (angle + np.pi) % (2.0 * np.pi) - np.pi


def _draw_points(rng: np.random.RandomState, n: int, area: Area) -> np.ndarray:
    x0, y0, x1, y1 = area
    return np.stack([rng.uniform(x0, x1, n), rng.uniform(y0, y1, n)], axis=-1)


def steer(frames: int, fps: float, area: Area, leg_length: np.ndarray, rng: np.random.RandomState,
          speed_range: Tuple[float, float] = (0.6, 1.4), turn_rate: float = 2.5, accel: float = 1.5,
          pause_probability: float = 0.5, pause_s: Tuple[float, float] = (1.5, 4.0),
          personal_space_m: float = 0.9) -> Motion:
    """Walk each person from waypoint to waypoint inside `area` (the area the hip centres keep to).

    Persons turn toward their waypoint at most `turn_rate` rad/s (slowing down while the heading is off),
    accelerate at most `accel` m/s^2, keep `personal_space_m` apart (a repulsion term) and, on arrival,
    pause with `pause_probability` for a time in `pause_s` to stand, crouch or reach with one or both arms."""
    P = len(leg_length)
    dt = 1.0 / fps
    x0, y0, x1, y1 = area
    pos = _draw_points(rng, P, area)
    for _ in range(50):  # spread the starting points apart
        gap = np.linalg.norm(pos[:, None] - pos[None], axis=-1) + np.eye(P) * 1e9
        close = gap.min(axis=1) < personal_space_m
        if not close.any():
            break
        pos[close] = _draw_points(rng, int(close.sum()), area)
    target = _draw_points(rng, P, area)
    yaw = rng.uniform(-np.pi, np.pi, P)
    preferred = rng.uniform(*speed_range, P)
    speed = np.zeros(P)
    phase = rng.uniform(0.0, 2.0 * np.pi, P)
    pause_left = np.zeros(P)
    action = np.zeros(P, dtype=int)  # 0 stand, 1 crouch, 2 reach left, 3 reach right, 4 reach both
    crouch, reach = np.zeros(P), np.zeros((P, 2))
    head_yaw = np.zeros(P)
    reach_arms = np.array([[0, 0], [0, 0], [1, 0], [0, 1], [1, 1]], dtype=float)
    out = {k: [] for k in Motion._fields}
    for _ in range(frames):
        to_target = target - pos
        error = _wrap(np.arctan2(to_target[:, 1], to_target[:, 0]) - yaw)
        walking = pause_left <= 0.0
        yaw = _wrap(yaw + np.where(walking, np.clip(error, -turn_rate * dt, turn_rate * dt), 0.0))
        wanted = np.where(walking, preferred * np.clip(np.cos(error), 0.0, 1.0) ** 2, 0.0)
        speed = speed + np.clip(wanted - speed, -accel * dt, accel * dt)
        heading = np.stack([np.cos(yaw), np.sin(yaw)], axis=-1)
        offset = pos[:, None] - pos[None]
        gap = np.linalg.norm(offset, axis=-1) + np.eye(P) * 1e9
        push = (np.clip(personal_space_m - gap, 0.0, None) / gap)[..., None] * offset
        pos = pos + speed[:, None] * heading * dt + push.sum(axis=1) * 2.0 * dt
        pos = np.clip(pos, [x0, y0], [x1, y1])
        phase = phase + 2.0 * np.pi * speed / (1.6 * leg_length) * dt

        arrived = walking & (np.linalg.norm(target - pos, axis=-1) < 0.3)
        n = int(arrived.sum())
        if n:
            pauses = rng.uniform(size=n) < pause_probability
            pause_left[arrived] = np.where(pauses, rng.uniform(*pause_s, n), 0.0)
            action[arrived] = rng.randint(0, 5, n)
            target[arrived] = _draw_points(rng, n, area)
        pause_left = pause_left - dt
        # Crouch and reach ramp up after a pause starts and back down before it ends (rate 2 per second).
        acting = (pause_left > 0.6)[:, None]
        crouch = np.clip(crouch + np.where(acting[:, 0] & (action == 1), 2.0, -2.0) * dt, 0.0, 1.0)
        reach = np.clip(reach + np.where(acting & (reach_arms[action] > 0), 2.0, -2.0) * dt, 0.0, 1.0)
        head_yaw = 0.98 * head_yaw + rng.normal(0.0, 0.04, P)
        for key, value in zip(Motion._fields, (pos, yaw, phase, np.clip(speed / 1.2, 0.0, 1.2),
                                               crouch, reach, np.clip(head_yaw, -0.9, 0.9))):
            out[key].append(np.array(value))
    return Motion(**{k: np.stack(v) for k, v in out.items()})


def body_angles(motion: Motion) -> BodyAngles:
    """Joint angles of a walking gait (legs and opposite arm swing scaled by speed) plus crouch and reach."""
    side_phase = motion.phase[..., None] + np.array([0.0, np.pi])  # (T, P, 2)
    gait = motion.gait[..., None]
    crouch = motion.crouch[..., None]
    reach = motion.reach
    swing = np.sin(side_phase)
    return BodyAngles(
        lean=0.05 + 0.45 * motion.crouch + 0.15 * reach.max(axis=-1),
        hip_flex=0.42 * gait * swing + 1.25 * crouch,
        knee_flex=gait * (0.12 + 0.8 * np.clip(np.sin(side_phase + 1.2), 0.0, None)) + 2.1 * crouch,
        shoulder_flex=-0.35 * gait * swing + 1.45 * reach + 0.3 * crouch,
        shoulder_abd=np.full_like(swing, 0.12) + 0.15 * crouch,
        elbow_flex=0.25 + 0.2 * gait * (1.0 + swing) + 0.5 * crouch - 0.2 * reach,
        head_yaw=motion.head_yaw,
        head_pitch=0.3 * motion.crouch + 0.25 * reach.max(axis=-1),
    )


@dataclass(frozen=True)
class Scene:
    """Simulated ground truth: joints (T, P, 17, 3) in metres at `fps`, and each person's bone lengths
    (P, len(BONES)) in the order of BONES."""

    joints: np.ndarray
    bone_lengths: np.ndarray
    fps: float
    area: Area
    seed: int

    @property
    def times(self) -> np.ndarray:
        """Time of each frame in seconds from the start."""
        return np.arange(len(self.joints)) / self.fps

    def save(self, path: str) -> None:
        """Write the scene as .npz (the ground truth `edgepose eval` reads)."""
        np.savez_compressed(path, joints=self.joints, bone_lengths=self.bone_lengths, fps=self.fps,
                            area=np.asarray(self.area), seed=self.seed)

    @classmethod
    def load(cls, path: str) -> "Scene":
        """Read a scene written by ``save``; errors name the file and what is wrong with it."""
        try:
            with np.load(path, allow_pickle=False) as data:
                joints = np.asarray(data["joints"], dtype=np.float64)
                scene = cls(joints, np.asarray(data["bone_lengths"]), float(data["fps"]),
                            tuple(float(a) for a in data["area"]), int(data["seed"]))
        except (OSError, KeyError, ValueError, TypeError, EOFError, zipfile.BadZipFile) as exc:
            # an empty file is an EOFError, a cut one a BadZipFile, a plain .npy or an array fps a TypeError
            raise ValueError(f"{path} is not a simulator ground truth (Scene.save .npz): {exc}") from None
        if joints.ndim != 4 or joints.shape[2:] != (NUM_JOINTS, 3):
            raise ValueError(f"{path}: joints must have shape (T, P, {NUM_JOINTS}, 3), got {joints.shape}")
        if not 0 < scene.fps < np.inf:
            raise ValueError(f"{path}: fps must be a finite frame rate > 0, got {scene.fps!r}")
        return scene


# The longest scene: 9.3 hours at 30 fps. The truth alone is 408 bytes per person and frame, and a recording
# writes a file per camera and frame: longer runs exhaust memory or disk before they end.
MAX_FRAMES = 1_000_000


def frame_count(seconds: float, fps: float) -> int:
    """The frames of a scene of `seconds` at `fps`; a ValueError unless both are finite and positive and make
    at least one frame (a scene without frames has nothing to stack) and at most MAX_FRAMES."""
    if not (0 < seconds < np.inf and 0 < fps < np.inf and seconds * fps > 0.5):
        raise ValueError(f"a scene of {seconds!r} s at {fps!r} fps: give a finite length and frame rate that make "
                         f"at least one frame (seconds >= 1 / fps)")
    if seconds * fps > MAX_FRAMES:
        raise ValueError(f"a scene of {seconds!r} s at {fps!r} fps is {seconds * fps:.3g} frames, more than the "
                         f"{MAX_FRAMES} a simulation holds: give a shorter length or a lower frame rate")
    return int(round(seconds * fps))


def simulate(area: Area, persons: int = 3, seconds: float = 10.0, fps: float = 30.0, seed: int = 0,
             margin_m: float = 0.8) -> Scene:
    """Simulate `persons` persons for `seconds` at `fps` inside `area` (x0, y0, x1, y1 metres).

    Hip centres keep `margin_m` from the area's edges, enough that reaching arms stay inside."""
    x0, y0, x1, y1 = (float(a) for a in area)
    if persons < 1:
        raise ValueError(f"simulate needs persons >= 1, got {persons!r}")
    frames = frame_count(seconds, fps)
    if x1 - x0 <= 2 * margin_m or y1 - y0 <= 2 * margin_m:
        raise ValueError(f"area {area!r} is too small for a margin of {margin_m:.2f} m: make it larger")
    rng = np.random.RandomState(seed)
    lengths = draw_bone_lengths(persons, rng)
    leg = lengths[:, _LIMBS["thigh"][0]] + lengths[:, _LIMBS["shin"][0]]
    inner = (x0 + margin_m, y0 + margin_m, x1 - margin_m, y1 - margin_m)
    motion = steer(frames, fps, inner, leg, rng)
    joints = forward_kinematics(lengths, motion.root_xy, motion.yaw, body_angles(motion))
    return Scene(joints, lengths, float(fps), (x0, y0, x1, y1), int(seed))
