"""Which camera pairs of a rig can see the same place: view frusta cut to the depth range (and to the volume
persons can be in, when given) that overlap. Computed once per rig and parameters, then cached.

The association compares detections only across overlapping pairs: in a large site most pairs never see the
same point, and their epipolar costs are the bulk of the work. The test is by sampling: a grid of pixels x
depths of each camera's cut frustum (``SAMPLES_PX`` x ``SAMPLES_DEPTH`` points) is projected into every other
camera; a pair overlaps when a sample of either lies in the other's image within its depth range. A sampled
test can miss a sliver of overlap narrower than the grid spacing (at 9 x 7 x 12 samples: 1/8 of the image
and 1/11 of the depth range, geometric), so the other camera's image and depth range are widened by
``MARGIN``: the association treats non-overlapping cameras as unable to see one person (a hypothesis never
holds both), so the test must err on the side of overlap.
"""
import weakref
from typing import Dict, Optional, Sequence, Tuple

import numpy as np
from edgepose.proto.camera import CameraRig, normalised_to_pixels

SAMPLES_PX = (9, 7)
SAMPLES_DEPTH = 12
MARGIN = 0.15   # the other camera's image and depth range widened by this fraction: the test errs on overlap

_Key = Tuple[float, float, Optional[Tuple[float, ...]]]
_CACHE: "weakref.WeakKeyDictionary[CameraRig, Dict[_Key, np.ndarray]]" = weakref.WeakKeyDictionary()


def check_volume(volume_m: Optional[Sequence[float]]) -> Optional[Tuple[float, ...]]:
    """The volume box (x_min, y_min, z_min, x_max, y_max, z_max) in world metres as a tuple, or None."""
    if volume_m is None:
        return None
    box = tuple(float(v) for v in volume_m)
    if len(box) != 6 or not all(np.isfinite(box)) or not all(lo < hi for lo, hi in zip(box[:3], box[3:])):
        raise ValueError(f"association volume_m is {list(volume_m)!r}: expected [x_min, y_min, z_min, x_max, "
                         "y_max, z_max] in world metres with each minimum below its maximum, or null")
    return box


def camera_overlap(rig: CameraRig, min_depth_m: float, max_depth_m: float,
                   volume_m: Optional[Sequence[float]] = None) -> np.ndarray:
    """(C, C) bool, symmetric: whether cameras a and b can see a common point at depths within
    [min_depth_m, max_depth_m] of both (and inside `volume_m` when given); False on the diagonal."""
    if not 0 <= min_depth_m < max_depth_m:
        raise ValueError(f"association depth range [{min_depth_m}, {max_depth_m}] m: expected 0 <= min_depth_m "
                         "< max_depth_m")
    box = check_volume(volume_m)
    key = (float(min_depth_m), float(max_depth_m), box)
    cached = _CACHE.setdefault(rig, {})
    if key not in cached:
        cached[key] = _overlap(rig, key[0], key[1], box)
    return cached[key]


def _overlap(rig: CameraRig, min_depth: float, max_depth: float, box: Optional[Tuple[float, ...]]) -> np.ndarray:
    C = len(rig)
    seen = np.zeros((C, C), dtype=bool)   # seen[a, b]: a sample of camera a's frustum lies in camera b's
    depths = np.geomspace(max(min_depth, 1e-3), max_depth, SAMPLES_DEPTH)
    for a in range(C):
        width, height = rig.sizes[a]
        u, v = np.meshgrid(np.linspace(-0.5, width - 0.5, SAMPLES_PX[0]), np.linspace(-0.5, height - 0.5, SAMPLES_PX[1]))
        pixels = np.stack([u.ravel(), v.ravel()], axis=-1)
        xn = rig[a].undistort_points(pixels)
        rays = np.concatenate([xn, np.ones((len(xn), 1))], axis=-1)
        in_camera = (rays[None] * depths[:, None, None]).reshape(-1, 3)
        world = (in_camera - rig.t[a]).dot(rig.R[a])   # R^T (X_cam - t)
        if box is not None:
            world = world[np.all((world >= box[:3]) & (world <= box[3:]), axis=-1)]
        if not len(world):
            continue
        in_cameras = rig.world_to_camera(world)   # (N, C, 3)
        z = in_cameras[..., 2]
        with np.errstate(divide="ignore", invalid="ignore"):   # points behind a camera: masked by their depth
            pixels = normalised_to_pixels(in_cameras[..., :2] / z[..., None], rig.K, rig.dist)
        margin = MARGIN * rig.sizes
        inside = (np.all((pixels >= -margin) & (pixels < rig.sizes + margin), axis=-1)
                  & (z >= (1 - MARGIN) * min_depth) & (z <= (1 + MARGIN) * max_depth))
        seen[a] = inside.any(axis=0)
    overlap = seen | seen.T
    np.fill_diagonal(overlap, False)
    return overlap
