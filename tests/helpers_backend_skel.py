"""Synthetic 3D skeletons for the skeleton-model, tracking and prediction tests: COCO-17 people whose bone
lengths are exactly the priors of edgepose.proto.joints.BONES, standing or walking (z up, metres)."""
import numpy as np
from edgepose.proto.joints import BONES, HIP_CENTRE, JOINT_INDEX, NECK, NUM_JOINTS

LENGTH = {(b.parent, b.child): b.length_m for b in BONES}


def _unit(v):
    v = np.asarray(v, dtype=np.float64)
    return v / np.linalg.norm(v)


def _length(a, b):
    return LENGTH[(a, b)]


def skeleton(phase: float = 0.0, swing: float = 0.0) -> np.ndarray:
    """One person facing +x at the origin (J, 3); legs and arms swing by `swing` radians times sin(phase)."""
    j = JOINT_INDEX
    pts = np.zeros((NUM_JOINTS + 2, 3))
    pts[HIP_CENTRE] = [0.0, 0.0, 0.95]
    pts[NECK] = pts[HIP_CENTRE] + _length(HIP_CENTRE, NECK) * np.array([0.0, 0.0, 1.0])
    pts[j["nose"]] = pts[NECK] + _length(NECK, j["nose"]) * _unit([0.3, 0.0, 1.0])
    for side, sign in (("left", 1.0), ("right", -1.0)):
        angle = sign * swing * np.sin(phase)
        leg = np.array([np.sin(angle), 0.0, -np.cos(angle)])
        arm = np.array([-np.sin(angle), 0.0, -np.cos(angle)])
        hip, knee, ankle = j[side + "_hip"], j[side + "_knee"], j[side + "_ankle"]
        pts[hip] = pts[HIP_CENTRE] + _length(HIP_CENTRE, hip) * np.array([0.0, sign, 0.0])
        pts[knee] = pts[hip] + _length(hip, knee) * leg
        pts[ankle] = pts[knee] + _length(knee, ankle) * leg
        shoulder, elbow, wrist = j[side + "_shoulder"], j[side + "_elbow"], j[side + "_wrist"]
        pts[shoulder] = pts[NECK] + _length(NECK, shoulder) * np.array([0.0, sign, 0.0])
        pts[elbow] = pts[shoulder] + _length(shoulder, elbow) * arm
        pts[wrist] = pts[elbow] + _length(elbow, wrist) * _unit(arm + [0.3, 0.0, 0.0])
        eye, ear = j[side + "_eye"], j[side + "_ear"]
        pts[eye] = pts[j["nose"]] + _length(j["nose"], eye) * _unit([-0.3, sign, 0.6])
        pts[ear] = pts[eye] + _length(eye, ear) * _unit([-1.0, sign, -0.2])
    return pts[:NUM_JOINTS]


def place(points: np.ndarray, x: float, y: float, heading: float) -> np.ndarray:
    """Rotate a skeleton about z by `heading` and move it to (x, y)."""
    c, s = np.cos(heading), np.sin(heading)
    rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return points @ rot.T + np.array([x, y, 0.0])


def walkers(times: np.ndarray, starts, velocities) -> np.ndarray:
    """Persons walking at constant velocity (m/s) from `starts` (x, y): (T, P, J, 3) for times (T,) in s."""
    out = np.zeros((len(times), len(starts), NUM_JOINTS, 3))
    for p, ((x0, y0), (vx, vy)) in enumerate(zip(starts, velocities)):
        heading = np.arctan2(vy, vx)
        for k, t in enumerate(times):
            phase = 2.0 * np.pi * 0.9 * t
            out[k, p] = place(skeleton(phase, 0.35), x0 + vx * t, y0 + vy * t, heading)
    return out


def bone_lengths(points: np.ndarray) -> np.ndarray:
    """Lengths (..., B) of the bones of BONES, virtual points as means of their joints."""
    neck = 0.5 * (points[..., 5, :] + points[..., 6, :])
    hips = 0.5 * (points[..., 11, :] + points[..., 12, :])
    full = np.concatenate([points, neck[..., None, :], hips[..., None, :]], axis=-2)
    parents = [b.parent for b in BONES]
    children = [b.child for b in BONES]
    return np.linalg.norm(full[..., children, :] - full[..., parents, :], axis=-1)
