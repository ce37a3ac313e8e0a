"""Per-rig constants of the backend's geometry, computed once per ``CameraRig`` and cached.

The backend steps over frame sets of one fixed rig; recomputing them every step costs numpy call overhead for
nothing. The cache is keyed by the rig object (weakly, so it goes with the rig): a rig's
cameras are fixed once built.
"""
import weakref
from typing import NamedTuple

import numpy as np
from edgepose.proto.camera import CameraRig


class RigConstants(NamedTuple):
    projection: np.ndarray   # (C, 3, 4) CameraRig.normalised_projection_matrices
    essential: np.ndarray    # (C, C, 3, 3) CameraRig.essential_matrices


_CACHE: "weakref.WeakKeyDictionary[CameraRig, RigConstants]" = weakref.WeakKeyDictionary()


def rig_constants(rig: CameraRig) -> RigConstants:
    """The cached constants of `rig` (computed on first use)."""
    constants = _CACHE.get(rig)
    if constants is None:
        constants = RigConstants(projection=np.ascontiguousarray(rig.normalised_projection_matrices),
                                 essential=np.ascontiguousarray(rig.essential_matrices()))
        _CACHE[rig] = constants
    return constants
