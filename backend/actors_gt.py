"""Loader for the Campus/Shelf ground truth ``actorsGT.mat`` (Belagiannis et al.).

The file holds ``actor3D``: a (1, A) cell array, one cell per actor, each a (F, 1) cell array of frames with a
14x3 array of joints in metres (layout ``edgepose.backend.metrics.SHELF14``) or an empty array where the actor
is absent. The loader returns one dense array (A, F, 14, 3) with NaN for absent actors.
"""
import os

import numpy as np
import scipy.io
from scipy.io.matlab import MatReadError

JOINTS = 14


class ActorsGTError(ValueError):
    """actorsGT.mat is missing or malformed; the message names the file, the entry and the fix."""


def load_actors_gt(path: str) -> np.ndarray:
    """Ground-truth 3D joints (A, F, 14, 3) in metres from an actorsGT.mat, NaN where an actor is absent."""
    if not os.path.isfile(path):   # loadmat would look for PATH.mat and report that one missing
        raise ActorsGTError(f"{path}: cannot read it: no such file, or a folder: pass the dataset's actorsGT.mat")
    try:
        mat = scipy.io.loadmat(path)
    except (OSError, ValueError, TypeError, IndexError, NotImplementedError, MatReadError) as exc:
        # scipy raises several kinds on truncated or foreign files (IndexError on a short header)
        raise ActorsGTError(f"{path}: cannot read as a MATLAB file ({exc}): "
                            "pass the dataset's actorsGT.mat") from None
    if "actor3D" not in mat:
        keys = sorted(k for k in mat if not k.startswith("__"))
        raise ActorsGTError(f"{path}: no 'actor3D' variable (found {keys}): pass the dataset's actorsGT.mat")
    cells = np.asarray(mat["actor3D"], dtype=object).reshape(-1)
    if cells.size == 0:
        raise ActorsGTError(f"{path}: 'actor3D' holds no actors")
    frames = [np.asarray(actor, dtype=object).reshape(-1) for actor in cells]
    counts = {len(f) for f in frames}
    if len(counts) != 1:
        raise ActorsGTError(f"{path}: actors have different frame counts {sorted(counts)}: "
                            "the file is cut short")
    out = np.full((len(frames), counts.pop(), JOINTS, 3), np.nan)
    for a, actor in enumerate(frames):
        for f, joints in enumerate(actor):
            joints = np.asarray(joints, dtype=np.float64)
            if joints.size == 0:
                continue
            if joints.shape != (JOINTS, 3) or not np.all(np.isfinite(joints)):
                raise ActorsGTError(f"{path}: actor {a + 1}, frame {f}: expected a finite {JOINTS}x3 array "
                                    f"or an empty one, got shape {joints.shape}")
            out[a, f] = joints
    return out
