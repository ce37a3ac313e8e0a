"""Left/right consistency per view, before triangulation: a view whose left and right joints of a COCO-17
pair (``proto.joints.FLIP``) are the other way round than the other views say is swapped back.

Per person and pair, over the views that see both joints (at least three): each view's two detections are
compared with the projections of the pair as the other views triangulate it (confidence-weighted DLT, the
triangulation's initial guess, the view's share taken out of the normal matrix). A view is swapped when the
sum of both joints' pixel errors drops below `ratio` x its current value and by more than `margin_px`; the
most convincing view is swapped first and the others scored again (the consensus improves as views are
corrected), until no view qualifies. A swap changes that sum by at most twice the distance between the two
detections (triangle inequality), so a pair closer than `margin_px` / 2 in a view (eyes or ears at a
distance, a limb seen edge-on), where noise alone could decide, is never swapped. Detectors' typical failure
is a whole body or a pair of legs mirrored in one view (seen from behind, crossed legs); deciding per pair
undoes both.
"""
import math
from typing import NamedTuple, Tuple

import numpy as np
from edgepose.proto.camera import CameraRig
from edgepose.proto.joints import FLIP

from .camera_kernels import reprojection_error, undistort
from .jit import kernel
from .rig_constants import rig_constants
from .triangulation import _add_view, _copy, _solve

PAIRS = np.array([(j, FLIP[j]) for j in range(len(FLIP)) if j < FLIP[j]], dtype=np.int64)  # (8, 2) left, right


class SwapCheck(NamedTuple):
    """The config's `triangulation.swap_*` keys (``proto.config_backend``)."""

    enabled: bool = True
    ratio: float = 0.5      # swap when the swapped error is below ratio x the current one ...
    margin_px: float = 15.0  # ... and lower by more than this (pixels, both joints together)

    def checked(self) -> "SwapCheck":
        """Self, or ValueError naming the bad setting."""
        if not (0 < self.ratio <= 1 and self.margin_px >= 0):
            raise ValueError(f"undo_swaps: ratio must be in (0, 1] and margin_px >= 0, got {self}")
        return self


@kernel
def _pair_errors(M, proj, K, dist, uv_l, uv_r, xn_l, xn_r, w_l, w_r, c: int, margin_px: float,
                 scratch) -> Tuple[float, float]:
    """(current, swapped) sum of pixel errors of view c's detections uv_l, uv_r (C, 2) against the pair as the
    other views triangulate it; M (2, 9) the normal matrices of the left and right joints over all candidate
    views, scratch (2, 9 + 3); (current, current) where the current sum is within `margin_px` (no swap could
    lower it by more). NaN when the other views leave a point undetermined."""
    for k in range(2):
        _copy(scratch[k, :9], M[k])
    _add_view(scratch[0, :9], proj[c], xn_l[c, 0], xn_l[c, 1], w_l[c], -1.0)
    _add_view(scratch[1, :9], proj[c], xn_r[c, 0], xn_r[c, 1], w_r[c], -1.0)
    _solve(scratch[0, :9], scratch[0, 9:])
    _solve(scratch[1, :9], scratch[1, 9:])
    L, R = scratch[0, 9:], scratch[1, 9:]
    keep = (reprojection_error(L[0], L[1], L[2], proj[c], K[c], dist[c], uv_l[c, 0], uv_l[c, 1])
            + reprojection_error(R[0], R[1], R[2], proj[c], K[c], dist[c], uv_r[c, 0], uv_r[c, 1]))
    if not keep > margin_px:    # no swap can lower it by more than the margin: spare the projections
        return keep, keep
    swap = (reprojection_error(L[0], L[1], L[2], proj[c], K[c], dist[c], uv_r[c, 0], uv_r[c, 1])
            + reprojection_error(R[0], R[1], R[2], proj[c], K[c], dist[c], uv_l[c, 0], uv_l[c, 1]))
    return keep, swap


@kernel
def _swap_entries(a, p: int, left: int, right: int, c: int) -> None:
    """Exchange a[p, left, c] and a[p, right, c] (each a row of the last axis)."""
    for e in range(a.shape[3]):
        a[p, left, c, e], a[p, right, c, e] = a[p, right, c, e], a[p, left, c, e]


@kernel
def _undo_swaps(joints, conf, cov, proj, K, dist, pairs, min_conf: float, ratio: float, margin_px: float):
    """``undo_swaps`` in place on joints (P, J, C, 2), conf (P, J, C, 1), cov (P, J, C, 3); returns the
    swapped mask (P, C, pairs)."""
    P, J, C = conf.shape[:3]
    swapped = np.zeros((P, C, len(pairs)), dtype=np.bool_)
    candidate = np.empty(C, dtype=np.bool_)
    xn_l, xn_r, w_l, w_r = np.empty((C, 2)), np.empty((C, 2)), np.empty(C), np.empty(C)
    M, scratch = np.empty((2, 9)), np.empty((2, 12))
    for p in range(P):
        for q in range(len(pairs)):
            left, right = pairs[q, 0], pairs[q, 1]
            n = 0
            for c in range(C):
                ok = conf[p, left, c, 0] > min_conf and conf[p, right, c, 0] > min_conf
                for e in range(2):
                    ok = ok and math.isfinite(joints[p, left, c, e]) and math.isfinite(joints[p, right, c, e])
                candidate[c] = ok
                if ok:
                    n += 1
                    xn_l[c, 0], xn_l[c, 1] = undistort(joints[p, left, c, 0], joints[p, left, c, 1], K[c], dist[c])
                    xn_r[c, 0], xn_r[c, 1] = undistort(joints[p, right, c, 0], joints[p, right, c, 1], K[c], dist[c])
                    w_l[c], w_r[c] = conf[p, left, c, 0], conf[p, right, c, 0]
            if n < 3:
                continue
            M.fill(0.0)
            for c in range(C):
                if candidate[c]:
                    _add_view(M[0], proj[c], xn_l[c, 0], xn_l[c, 1], w_l[c], 1.0)
                    _add_view(M[1], proj[c], xn_r[c, 0], xn_r[c, 1], w_r[c], 1.0)
            for _ in range(n):  # each round swaps the most convincing view; a round that swaps none ends
                best, best_ratio = -1, ratio
                for c in range(C):
                    if not candidate[c]:
                        continue
                    keep, swap = _pair_errors(M, proj, K, dist, joints[p, left], joints[p, right], xn_l, xn_r, w_l, w_r,
                                              c, margin_px, scratch)
                    if swap < best_ratio * keep and keep - swap > margin_px:
                        best, best_ratio = c, swap / keep
                if best < 0:
                    break
                c = best
                _add_view(M[0], proj[c], xn_l[c, 0], xn_l[c, 1], w_l[c], -1.0)
                _add_view(M[1], proj[c], xn_r[c, 0], xn_r[c, 1], w_r[c], -1.0)
                for e in range(2):
                    xn_l[c, e], xn_r[c, e] = xn_r[c, e], xn_l[c, e]
                w_l[c], w_r[c] = w_r[c], w_l[c]
                _add_view(M[0], proj[c], xn_l[c, 0], xn_l[c, 1], w_l[c], 1.0)
                _add_view(M[1], proj[c], xn_r[c, 0], xn_r[c, 1], w_r[c], 1.0)
                _swap_entries(joints, p, left, right, c)
                _swap_entries(conf, p, left, right, c)
                _swap_entries(cov, p, left, right, c)
                swapped[p, c, q] = not swapped[p, c, q]
    return swapped


def undo_swaps(rig: CameraRig, joints: np.ndarray, conf: np.ndarray, cov: np.ndarray, min_conf: float = 0.3,
               check: SwapCheck = SwapCheck()):
    """The detections (joints (P, J, C, 2), conf (P, J, C), cov (P, J, C, 3), ``triangulate``'s input) with
    mirrored left/right pairs swapped back, as new arrays, and the mask swapped (P, C, len(PAIRS)) of the
    pairs (rows of PAIRS) swapped per view. A view counts where conf > `min_conf` and the joint is finite.
    With check.enabled False the input comes back as it is."""
    joints, conf, cov = (np.array(a, dtype=np.float64) for a in (joints, conf, cov))   # copies: swapped in place
    P, J, C = conf.shape
    if joints.shape != (P, J, C, 2) or cov.shape != (P, J, C, 3) or C != len(rig) or J != len(FLIP):
        raise ValueError(f"undo_swaps: expected joints (P, {len(FLIP)}, {len(rig)}, 2), conf (P, {len(FLIP)}, "
                         f"{len(rig)}) and cov (P, {len(FLIP)}, {len(rig)}, 3), got {joints.shape}, {conf.shape}, "
                         f"{cov.shape}")
    check = check.checked()
    if not check.enabled:
        return joints, conf, cov, np.zeros((P, C, len(PAIRS)), dtype=bool)
    swapped = _undo_swaps(joints, conf[..., None], cov, rig_constants(rig).projection, rig.K, rig.dist, PAIRS,
                          float(min_conf), float(check.ratio), float(check.margin_px))
    return joints, conf, cov, swapped
