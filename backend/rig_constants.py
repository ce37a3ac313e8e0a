"""Per-rig constants of the backend's geometry, computed once per ``CameraRig`` and cached.

The backend steps over frame sets of one fixed rig; recomputing them every step costs numpy call overhead for
nothing. The cache is keyed by the rig object (weakly, so it goes with the rig): a rig's
cameras are fixed once built.
"""
import weakref
from typing import NamedTuple

import numpy as np
from edgepose.proto.camera import CameraRig, skew

# The entries of a symmetric 4x4 normal matrix that the solve reads (row-major indices): the 3x3 block's upper
# triangle a00 a01 a02 a11 a12 a22, then the last column's m03 m13 m23.
USED = np.array([0, 1, 2, 5, 6, 10, 3, 7, 11])


class NormalBasis(NamedTuple):
    """Per-camera constants of ``triangulation.view_normals``: the six 4x4 matrices (their `USED` entries)
    whose combinations are a view's share of the DLT normal matrix, and the squared-row-norm coefficients."""

    basis: np.ndarray   # (C, 6, 9)
    p3p3: np.ndarray    # (C, 1) |p3|^2
    p3pk2: np.ndarray   # (C, 2) 2 p3 . pk
    pkpk: np.ndarray    # (C, 2) |pk|^2


def normal_basis(proj: np.ndarray) -> NormalBasis:
    """The per-camera constants of ``view_normals`` for projection matrices proj (C, 3, 4)."""
    p3, pk = proj[:, 2], proj[:, :2]  # (C, 4), (C, 2, 4)
    p3p3 = p3[:, :, None] * p3[:, None, :]
    cross = p3[:, None, :, None] * pk[:, :, None, :]
    basis = np.stack([np.broadcast_to(p3p3[:, None], cross.shape), -(cross + np.swapaxes(cross, -1, -2)),
                      pk[:, :, :, None] * pk[:, :, None, :]], axis=2).reshape(len(proj), 6, 16)[..., USED]
    return NormalBasis(basis, np.sum(p3 * p3, -1)[:, None], 2.0 * np.sum(pk * p3[:, None], -1), np.sum(pk * pk, -1))


class RigConstants(NamedTuple):
    projection: np.ndarray   # (C, 3, 4) CameraRig.normalised_projection_matrices
    normals: NormalBasis     # normal_basis(projection)
    centres: np.ndarray      # (C, 3) optical centres in the world, -R^T t
    plucker_maps: np.ndarray  # (C, 6, 3): homogeneous normalised point x -> Plücker coordinates (r, m) of its
                              # viewing ray in the world, r = R^T x, m = centre x r
    line_maps: np.ndarray    # (2 C, 6): rows 2c, 2c + 1 map a ray's Plücker coordinates (r, m) to the first two
                             # coefficients of its epipolar line in camera c, R_c (m - centre_c x r)


_CACHE: "weakref.WeakKeyDictionary[CameraRig, RigConstants]" = weakref.WeakKeyDictionary()


def rig_constants(rig: CameraRig) -> RigConstants:
    """The cached constants of `rig` (computed on first use)."""
    constants = _CACHE.get(rig)
    if constants is None:
        centres = -np.einsum("cba,cb->ca", rig.R, rig.t)
        line_maps = np.concatenate([-np.matmul(rig.R, skew(centres)), rig.R], axis=2)[:, :2].reshape(-1, 6)
        rotate = np.swapaxes(rig.R, 1, 2)
        plucker_maps = np.concatenate([rotate, np.matmul(skew(centres), rotate)], axis=1)
        projection = rig.normalised_projection_matrices
        constants = RigConstants(projection, normal_basis(projection), centres, plucker_maps, line_maps)
        _CACHE[rig] = constants
    return constants
