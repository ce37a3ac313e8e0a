"""Joint sets as data, their maps onto COCO-17 (the sensors' set), and the skeleton's bones with limb priors.

Every array of joints in edgepose is in COCO-17 order unless a name says otherwise. A map is a tuple with one
entry per COCO-17 joint: the index of that joint in the source set, or -1 where the source has none.
"""
from typing import NamedTuple, Tuple

import numpy as np

COCO17 = (
    "nose", "left_eye", "right_eye", "left_ear", "right_ear",
    "left_shoulder", "right_shoulder", "left_elbow", "right_elbow", "left_wrist", "right_wrist",
    "left_hip", "right_hip", "left_knee", "right_knee", "left_ankle", "right_ankle",
)
NUM_JOINTS = len(COCO17)
JOINT_INDEX = {name: i for i, name in enumerate(COCO17)}

# Mirror image of each COCO-17 joint (left <-> right), for flip tests and left/right confusion.
FLIP = tuple(
    JOINT_INDEX[n.replace("left_", "right_") if n.startswith("left_") else n.replace("right_", "left_")]
    for n in COCO17
)

# Joint classes reported by the evaluation (paper Table I).
JOINT_CLASSES = {
    "shoulders": (5, 6), "elbows": (7, 8), "wrists": (9, 10),
    "hips": (11, 12), "knees": (13, 14), "ankles": (15, 16),
}

BODY25 = (
    "nose", "neck", "right_shoulder", "right_elbow", "right_wrist", "left_shoulder", "left_elbow",
    "left_wrist", "mid_hip", "right_hip", "right_knee", "right_ankle", "left_hip", "left_knee", "left_ankle",
    "right_eye", "left_eye", "right_ear", "left_ear", "left_big_toe", "left_small_toe", "left_heel",
    "right_big_toe", "right_small_toe", "right_heel",
)
COCO18 = BODY25[:8] + BODY25[9:15] + BODY25[15:19]
# OpenPose BODY_25B starts with the COCO-17 joints in COCO order, then neck, head top and feet.
BODY25B = COCO17 + (
    "neck", "head_top", "left_big_toe", "left_small_toe", "left_heel",
    "right_big_toe", "right_small_toe", "right_heel",
)
BLAZEPOSE33 = (
    "nose", "left_eye_inner", "left_eye", "left_eye_outer", "right_eye_inner", "right_eye", "right_eye_outer",
    "left_ear", "right_ear", "mouth_left", "mouth_right", "left_shoulder", "right_shoulder", "left_elbow",
    "right_elbow", "left_wrist", "right_wrist", "left_pinky", "right_pinky", "left_index", "right_index",
    "left_thumb", "right_thumb", "left_hip", "right_hip", "left_knee", "right_knee", "left_ankle",
    "right_ankle", "left_heel", "right_heel", "left_foot_index", "right_foot_index",
)

JOINT_SETS = {"coco17": COCO17, "coco18": COCO18, "body25": BODY25, "body25b": BODY25B, "blazepose33": BLAZEPOSE33}


def map_to_coco17(source: Tuple[str, ...]) -> Tuple[int, ...]:
    """Index in `source` of each COCO-17 joint, by name; -1 where `source` lacks the joint."""
    index = {name: i for i, name in enumerate(source)}
    return tuple(index.get(name, -1) for name in COCO17)


TO_COCO17 = {name: map_to_coco17(names) for name, names in JOINT_SETS.items()}


def remap_to_coco17(values: np.ndarray, layout: str, axis: int = -2) -> np.ndarray:
    """Reorder joint data from `layout` into COCO-17 along `axis`; joints the layout lacks are zero."""
    if layout not in TO_COCO17:
        raise ValueError("joint layout %r is unknown: use one of %s" % (layout, ", ".join(sorted(TO_COCO17))))
    mapping = np.asarray(TO_COCO17[layout])
    values = np.asarray(values)
    taken = np.take(values, np.maximum(mapping, 0), axis=axis)
    shape = [1] * taken.ndim
    shape[axis] = NUM_JOINTS
    return np.where((mapping >= 0).reshape(shape), taken, 0)


class Bone(NamedTuple):
    """A limb between two skeleton points with its length prior (metres, mean and standard deviation).

    Points are COCO-17 indices, or the virtual points NECK (mid-shoulder) and HIP_CENTRE (mid-hip).
    """

    parent: int
    child: int
    length_m: float
    sigma_m: float


NECK = NUM_JOINTS
HIP_CENTRE = NUM_JOINTS + 1
# Virtual points as the mean of two joints: index -> (joint a, joint b).
VIRTUAL_POINTS = {NECK: (5, 6), HIP_CENTRE: (11, 12)}


def _bones() -> Tuple[Bone, ...]:
    """The skeleton model's bones, with the priors of the paper's authors' backend (metres)."""
    j = JOINT_INDEX
    pairs = []
    for side in ("left", "right"):
        pairs += [
            (HIP_CENTRE, j[side + "_hip"], 0.134, 0.033),
            (j[side + "_hip"], j[side + "_knee"], 0.449, 0.051),
            (j[side + "_knee"], j[side + "_ankle"], 0.446, 0.051),
            (NECK, j[side + "_shoulder"], 0.15, 0.042),
            (j[side + "_shoulder"], j[side + "_elbow"], 0.28, 0.045),
            (j[side + "_elbow"], j[side + "_wrist"], 0.25, 0.063),
            (j["nose"], j[side + "_eye"], 0.05, 0.035),
            (j[side + "_eye"], j[side + "_ear"], 0.10, 0.05),
        ]
    pairs += [(NECK, j["nose"], 0.20, 0.025), (HIP_CENTRE, NECK, 0.50, 0.071)]
    return tuple(Bone(*p) for p in pairs)


BONES = _bones()

