"""Which camera pairs of a rig can see the same place: view frusta cut to the depth range (and to the volume
persons can be in, when given) that overlap. Computed once per rig and parameters, then cached.

The association compares detections only across overlapping pairs: in a large site most pairs never see the
same point, and their epipolar costs are the bulk of the work. The test is by sampling: a grid of pixels x
depths of each camera's cut frustum (``SAMPLES_PX`` x ``SAMPLES_DEPTH`` points) is projected into every other
camera; a pair overlaps when a sample of either lies in the other's image within its depth range. A sampled
test can miss a sliver of overlap narrower than the grid spacing (at 9 x 7 x 12 samples: 1/8 of the image
and 1/11 of the depth range, geometric), so the other camera's image and depth range are widened by
``MARGIN``: the association treats non-overlapping cameras as unable to see one person (a hypothesis never
holds both), so the test must err on the side of overlap. The projections run in a kernel that stops at a
pair's first sample inside (64 cameras that all see each other: 0.58 s -> 0.04 s at the first frame set).
"""
import weakref
from typing import Dict, Optional, Sequence, Tuple

import numpy as np
from edgepose.proto.camera import CameraRig

from .camera_kernels import camera_point, to_pixels
from .jit import kernel
from .rig_constants import rig_constants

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
    depths = np.geomspace(max(min_depth, 1e-3), max_depth, SAMPLES_DEPTH)
    samples = np.zeros((C, SAMPLES_PX[0] * SAMPLES_PX[1] * SAMPLES_DEPTH, 3))   # each camera's cut frustum
    valid = np.zeros(samples.shape[:2], dtype=bool)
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
        samples[a, :len(world)], valid[a, :len(world)] = world, True
    seen = _seen(samples, valid, rig_constants(rig).projection, rig.K, rig.dist, rig.sizes, MARGIN,
                 (1 - MARGIN) * min_depth, (1 + MARGIN) * max_depth)
    overlap = seen | seen.T
    np.fill_diagonal(overlap, False)
    return overlap


@kernel
def _seen(samples, valid, proj, K, dist, sizes, margin: float, z_lo: float, z_hi: float):
    """(C, C) seen[a, b]: whether a valid sample of camera a's frustum (samples (C, N, 3) world points, valid
    (C, N)) lies in camera b's image widened by `margin` x its size, at a depth in [z_lo, z_hi] (points at or
    behind the camera never do). Stops at the first such sample of a pair: in a site where every camera sees
    the others, that is a few samples per pair instead of all of them."""
    C, N = valid.shape
    seen = np.zeros((C, C), dtype=np.bool_)
    for a in range(C):
        for b in range(C):
            width, height = sizes[b, 0], sizes[b, 1]
            mu, mv = margin * width, margin * height
            for n in range(N):
                if not valid[a, n]:
                    continue
                c0, c1, c2 = camera_point(samples[a, n, 0], samples[a, n, 1], samples[a, n, 2], proj[b])
                if not (c2 > 0.0 and z_lo <= c2 <= z_hi):
                    continue
                u, v = to_pixels(c0 / c2, c1 / c2, K[b], dist[b])
                if -mu <= u < width + mu and -mv <= v < height + mv:
                    seen[a, b] = True
                    break
    return seen
