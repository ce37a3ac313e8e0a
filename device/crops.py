"""Crop geometry for the pose net: crop boxes, their affine maps, matching (IoU from `boxes`), preprocessing.

Pixels follow OpenCV: pixel centres at integer coordinates, so pixel i covers [i - 0.5, i + 0.5]. A crop box
(x0, y0, x1, y1) maps onto an output of width W and height H by sending x0 -> -0.5 and x1 -> W - 0.5 (the
outer edges of the first and last pixel). The same rule gives image -> model input (256x192) and
image -> heatmap (64x48). Where a model's heatmap cells sit on its input is the model's (its spec's
`heatmap.stride`, `heatmap.offset_px`): `heatmap_affine` composes that map with the crop's.
Boxes are float64 arrays of shape (N, 4); affine maps are (N, 2, 3) arrays acting on column vectors (x, y, 1).

Rotated crops: a crop is its box turned by an angle (N,) in radians about the box's centre, the box's width
and height being the crop's sides along its own axes. Angle a puts the crop's up axis along (sin a, -cos a)
in the image (a > 0 turns it clockwise on screen, as mediapipe's ROI rotation), so a person whose
hips -> shoulders vector points that way stands upright in the crop (`up_angle`, `crop_angle_from_joints`).
Angle 0 is the plain box; angles None means all 0.
"""
import functools
import math
from typing import List, Optional, Sequence, Tuple

import cv2
import numpy as np
from edgepose.proto.joints import JOINT_INDEX
from scipy.optimize import linear_sum_assignment

from .boxes import as_boxes, iou
from .pixel_table import Quantisation, pixel_table

# (hip, shoulder) of each side, COCO-17: each side's torso vector points from the hip to the shoulder.
_TORSO_SIDES = ((JOINT_INDEX["left_hip"], JOINT_INDEX["left_shoulder"]),
                (JOINT_INDEX["right_hip"], JOINT_INDEX["right_shoulder"]))


def crop_boxes(boxes: np.ndarray, aspect: float = 0.75, scale: float = 1.25) -> np.ndarray:
    """Pad each box about its centre to width / height = `aspect` (the model input's), then scale it.

    Box by box in Python floats, for the reason `boxes` gives (5 us against numpy's 16 us for one box)."""
    return np.array(crop_box_rows(as_boxes(boxes, "boxes").tolist(), aspect, scale)).reshape(-1, 4)


def crop_box_rows(boxes: Sequence[Sequence[float]], aspect: float = 0.75,
                  scale: float = 1.25) -> List[Tuple[float, float, float, float]]:
    """`crop_boxes` of boxes given as rows of Python floats (x0, y0, x1, y1), as such rows: for callers that
    stay in Python floats (few boxes)."""
    factor, inverse = 0.5 * scale, 1.0 / aspect
    out = []
    for x0, y0, x1, y1 in boxes:
        width, height = x1 - x0, y1 - y0
        half_width, half_height = factor * max(width, height * aspect), factor * max(height, width * inverse)
        centre_x, centre_y = (x0 + x1) * 0.5, (y0 + y1) * 0.5
        out.append((centre_x - half_width, centre_y - half_height, centre_x + half_width, centre_y + half_height))
    return out


def keypoint_boxes(joints: np.ndarray, conf: np.ndarray, threshold: float = 0.3,
                   angles: Optional[np.ndarray] = None) -> np.ndarray:
    """Tight box (N, 4) of each person's joints with conf > `threshold`; NaN for a person without any.

    With `angles` (N,), the tight box along each crop's own axes (see the module docstring): its centre is
    the rotated rectangle's centre in image px, its width and height the rectangle's sides."""
    masked = np.where((np.asarray(conf) > threshold)[..., None], np.asarray(joints, dtype=np.float64), np.nan)
    if angles is None:
        return np.concatenate([np.fmin.reduce(masked, axis=1), np.fmax.reduce(masked, axis=1)], axis=1)
    cos, sin = np.cos(angles)[:, None], np.sin(angles)[:, None]
    x, y = masked[..., 0], masked[..., 1]
    along = np.stack([x * cos + y * sin, y * cos - x * sin], axis=-1)  # coordinates on the crop's x, y axes
    low, high = np.fmin.reduce(along, axis=1), np.fmax.reduce(along, axis=1)
    middle, half = (low + high) * 0.5, (high - low) * 0.5
    centre = np.stack([middle[:, 0] * cos[:, 0] - middle[:, 1] * sin[:, 0],
                       middle[:, 0] * sin[:, 0] + middle[:, 1] * cos[:, 0]], axis=1)
    return np.concatenate([centre - half, centre + half], axis=1)


def up_angle(vectors: np.ndarray) -> np.ndarray:
    """Crop angles (...) that turn image vectors (..., 2) to point straight up in the crop: atan2(x, -y)."""
    vectors = np.asarray(vectors, dtype=np.float64)
    return np.arctan2(vectors[..., 0], -vectors[..., 1])


def crop_angle_from_joints(joints: np.ndarray, conf: np.ndarray, threshold: float = 0.3) -> np.ndarray:
    """Crop angle (N,) of each person (COCO-17 joints (N, 17, 2) in image px, conf (N, 17)) from the direction
    hips -> shoulders: the mean of each side's hip -> shoulder vector over the sides whose hip and shoulder
    both have conf > `threshold` (one side alone still gives the torso's direction, where mixing one side's
    hip with the other's shoulder would tilt it). NaN for a person with no such side (keep the last angle)."""
    joints, conf = np.asarray(joints, dtype=np.float64), np.asarray(conf)
    total = np.zeros((len(joints), 2))
    for hip, shoulder in _TORSO_SIDES:
        both = (conf[:, hip] > threshold) & (conf[:, shoulder] > threshold)
        total += np.where(both[:, None], joints[:, shoulder] - joints[:, hip], 0.0)
    angles = up_angle(total)
    angles[~total.any(axis=1)] = np.nan
    return angles


def _as_angles(angles: Optional[np.ndarray], count: int) -> np.ndarray:
    """Crop angles as (count,) float64, zeros for None; an error names a wrong shape or a non-finite angle."""
    if angles is None:
        return np.zeros(count)
    angles = np.asarray(angles, dtype=np.float64)
    if angles.shape != (count,) or not np.all(np.isfinite(angles)):
        raise ValueError(f"crop angles must be ({count},) finite radians, one per crop, got {angles.tolist()}")
    return angles


def _affine_rows(crops: np.ndarray, out_wh: Tuple[int, int],
                 angles: Optional[np.ndarray] = None) -> List[Tuple[float, ...]]:
    """Per crop its image -> output affine (`crop_affine`) as the row-major tuple (a, b, tx, c, d, ty) of
    Python floats: crops are few, and there numpy's per-call cost is the whole cost (see `boxes`; 4 us against
    40 for one turned crop under numpy 1.16)."""
    boxes = as_boxes(crops, "crops").tolist()
    if not all(0 < x1 - x0 < math.inf and 0 < y1 - y0 < math.inf for x0, y0, x1, y1 in boxes):  # NaN fails
        bad = [box for box in boxes if not (0 < box[2] - box[0] < math.inf and 0 < box[3] - box[1] < math.inf)]
        raise ValueError(f"crops need a finite positive width and height, got {bad}; build them with crop_boxes()")
    out_w, out_h = float(out_wh[0]), float(out_wh[1])
    if angles is None:
        return [(out_w / (x1 - x0), 0.0, -x0 * (out_w / (x1 - x0)) - 0.5,
                 0.0, out_h / (y1 - y0), -y0 * (out_h / (y1 - y0)) - 0.5) for x0, y0, x1, y1 in boxes]
    rows = []
    for (x0, y0, x1, y1), angle in zip(boxes, _as_angles(angles, len(boxes)).tolist()):
        cos, sin = math.cos(angle), math.sin(angle)
        gain_x, gain_y = out_w / (x1 - x0), out_h / (y1 - y0)
        # Rows: the crop's x axis (cos, sin) and y axis (-sin, cos) in the image, each scaled to output px.
        a, b, c, d = gain_x * cos, gain_x * sin, -gain_y * sin, gain_y * cos
        centre_x, centre_y = (x0 + x1) * 0.5, (y0 + y1) * 0.5
        rows.append((a, b, out_w * 0.5 - 0.5 - (a * centre_x + b * centre_y),
                     c, d, out_h * 0.5 - 0.5 - (c * centre_x + d * centre_y)))
    return rows


def _inverse_row(a: float, b: float, tx: float, c: float, d: float, ty: float) -> Tuple[float, ...]:
    """The inverse of the affine (a, b, tx, c, d, ty) (row-major 2x3), in the same form."""
    det = a * d - b * c
    ia, ib, ic, id_ = d / det, -b / det, -c / det, a / det
    return ia, ib, -(ia * tx + ib * ty), ic, id_, -(ic * tx + id_ * ty)


def _as_affines(rows: List[Tuple[float, ...]]) -> np.ndarray:
    return np.array(rows, dtype=np.float64).reshape(len(rows), 2, 3)


def crop_affine(crops: np.ndarray, out_wh: Tuple[int, int], angles: Optional[np.ndarray] = None) -> np.ndarray:
    """Affine maps (N, 2, 3) from image px onto an output of `out_wh` = (width, height) spanning each crop,
    turned by `angles` (N,) radians about its centre (None: not turned; see the module docstring)."""
    return _as_affines(_affine_rows(crops, out_wh, angles))


def turned_bounds(boxes: np.ndarray, angles: Optional[np.ndarray] = None) -> np.ndarray:
    """Axis-aligned boxes (N, 4) holding each box (N, 4) turned by its angle (N,) about its centre: the image
    area a turned crop covers (the box itself where the angle is 0 or `angles` None)."""
    boxes = as_boxes(boxes, "boxes")
    if angles is None:
        return boxes
    cos, sin = np.abs(np.cos(angles)), np.abs(np.sin(angles))
    half_w, half_h = (boxes[:, 2] - boxes[:, 0]) * 0.5, (boxes[:, 3] - boxes[:, 1]) * 0.5
    half = np.stack([half_w * cos + half_h * sin, half_w * sin + half_h * cos], axis=1)
    centre = (boxes[:, :2] + boxes[:, 2:]) * 0.5
    return np.concatenate([centre - half, centre + half], axis=1)


def heatmap_affine(crops: np.ndarray, input_wh: Tuple[int, int], input_from_heatmap: np.ndarray,
                   angles: Optional[np.ndarray] = None) -> np.ndarray:
    """Heatmap px -> image px maps (N, 2, 3) of crops (N, 4) turned by `angles` (N,): the model's heatmap ->
    input map `input_from_heatmap` (2, 3) (`posenet.heatmap_to_input`), then each crop's input -> image map
    (the inverse of `crop_affine`). Composed crop by crop in Python floats (see `_affine_rows`)."""
    (p, q, r), (s, t, u) = np.asarray(input_from_heatmap, dtype=np.float64).reshape(2, 3).tolist()
    rows = []
    for row in _affine_rows(crops, input_wh, angles):
        a, b, tx, c, d, ty = _inverse_row(*row)
        rows.append((a * p + b * s, a * q + b * t, a * r + b * u + tx, c * p + d * s, c * q + d * t, c * r + d * u + ty))
    return _as_affines(rows)


def invert_affine(affine: np.ndarray) -> np.ndarray:
    """Inverse of each 2x3 affine map in an (..., 2, 3) array (map by map in Python floats: maps are few)."""
    affine = np.asarray(affine, dtype=np.float64)
    if affine.shape[-2:] != (2, 3):
        raise ValueError(f"affine maps must have shape (..., 2, 3), got {affine.shape}")
    rows = [_inverse_row(*row) for row in affine.reshape(-1, 6).tolist()]
    return np.array(rows, dtype=np.float64).reshape(affine.shape)


def apply_affine(affine: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Map points (N, ..., 2) through the affine (N, 2, 3) of their crop (one batched product)."""
    affine = np.asarray(affine, dtype=np.float64)
    points = np.asarray(points, dtype=np.float64)
    n = len(affine)
    mapped = np.matmul(points.reshape(n, points.size // max(2 * n, 1), 2), affine[:, :, :2].transpose(0, 2, 1))
    mapped += affine[:, None, :, 2]
    return mapped.reshape(points.shape)


def transform_covariance(affine: np.ndarray, cov: np.ndarray) -> np.ndarray:
    """Map covariances (N, ..., 3) as xx, xy, yy through the linear part A of their crop's affine (N, 2, 3):
    C -> A C A^T, as one 3x3 matrix per crop acting on (xx, xy, yy).

    The matrices are built crop by crop in Python floats (`covariance_map`; crops are few, see `boxes`: 8 us
    against 15 for one crop), the products for all joints in one batched matmul."""
    maps = [covariance_map(a, b, c, d) for (a, b, _), (c, d, _) in np.asarray(affine, dtype=np.float64).tolist()]
    cov = np.asarray(cov, dtype=np.float64)
    n = len(maps)
    return np.matmul(cov.reshape(n, cov.size // max(3 * n, 1), 3), np.array(maps).reshape(n, 3, 3)).reshape(cov.shape)


def covariance_map(a: float, b: float, c: float, d: float, scale: float = 1.0) -> Tuple[float, ...]:
    """The 3x3 matrix M, row by row in one flat tuple of Python floats (numpy builds an array from flat
    tuples faster than from nested ones), that takes a covariance (xx, xy, yy) as a row vector, times M, to
    scale * A C A^T for the linear part A = [[a, b], [c, d]]: rows for input xx, xy, yy."""
    a2, c2 = 2.0 * scale * a, 2.0 * scale * c
    return (scale * a * a, scale * a * c, scale * c * c, a2 * b, scale * (a * d + b * c), c2 * d,
            scale * b * b, scale * b * d, scale * d * d)


def joint_maps(affine: np.ndarray, cov_scale: float = 1.0, name: str = "affine") -> np.ndarray:
    """Per crop the (6, 5) matrix taking a joint's row (x, y, 1, xx, xy, yy) to (u, v, xx, xy, yy): its crop's
    affine (N, 2, 3) on the point, `cov_scale` A C A^T (`covariance_map`) on the covariance, so that one
    batched product maps every joint and its covariance. Built crop by crop in Python floats (crops are few,
    see `boxes`), from one flat list (np.fromiter takes it faster than np.array takes nested rows)."""
    affine = np.asarray(affine, dtype=np.float64)
    if affine.ndim != 3 or affine.shape[1:] != (2, 3):
        raise ValueError(f"{name} must have shape (N, 2, 3), one affine per crop, got {affine.shape}")
    values = []
    for (a, b, tx), (c, d, ty) in affine.tolist():
        cov = covariance_map(a, b, c, d, cov_scale)
        values += (a, c, 0.0, 0.0, 0.0,
                   b, d, 0.0, 0.0, 0.0,
                   tx, ty, 0.0, 0.0, 0.0,
                   0.0, 0.0) + cov[:3] + (0.0, 0.0) + cov[3:6] + (0.0, 0.0) + cov[6:]
    return np.fromiter(values, np.float64, 30 * len(affine)).reshape(len(affine), 6, 5)


def match_boxes(a: np.ndarray, b: np.ndarray, min_iou: float) -> Tuple[np.ndarray, np.ndarray]:
    """Hungarian matching of boxes `a` to boxes `b` on 1 - IoU; pairs with IoU < `min_iou` are rejected.

    Returns the matched index arrays (ia, ib), pair by pair in increasing ia.
    """
    overlap = iou(a, b)
    if overlap.size == 0:
        empty = np.zeros(0, dtype=np.int64)
        return empty, empty
    ia, ib = assign(1.0 - overlap)
    good = overlap[ia, ib] >= min_iou
    return ia[good], ib[good]


def assign(cost: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """The minimum-cost assignment of a (non-empty) cost matrix's rows to its columns as int64 index arrays
    (rows, columns), in increasing row: `linear_sum_assignment`'s. With one row or one column it is that one
    with its cheapest partner (the first of equals, as the solver picks), which spares the solver's fixed cost
    on the usual one-person frame (about 5 us; 110 us with the board's SciPy 1.1, whose solver is Python)."""
    rows, columns = assign_rows(np.asarray(cost, dtype=np.float64).tolist())
    return np.array(rows, dtype=np.int64), np.array(columns, dtype=np.int64)


def assign_rows(cost: List[List[float]]) -> Tuple[List[int], List[int]]:
    """`assign` of a (non-empty, finite) cost matrix given as rows of Python floats, as lists of indices: for
    callers that stay in Python floats."""
    width = len(cost[0])
    if len(cost) == 1 or width == 1:
        flat = [value for row in cost for value in row]
        ia, ib = divmod(min(range(len(flat)), key=flat.__getitem__), width)  # the first of equals, as argmin
        return [ia], [ib]
    ia, ib = linear_sum_assignment(np.array(cost))
    return ia.tolist(), ib.tolist()


@functools.lru_cache(maxsize=16)
def _lookup(quant: Optional[Quantisation], pixel_range: Tuple[float, float]) -> Optional[np.ndarray]:
    """`pixel_table` for the input, or None when it is the identity on uint8 (a common Edge TPU input)."""
    table = pixel_table(pixel_range, quant)
    return None if table.dtype == np.uint8 and np.array_equal(table, np.arange(256)) else table


def preprocess(image: np.ndarray, box: Sequence[float], input_hw: Tuple[int, int],
               quant: Optional[Quantisation] = None, pixel_range: Tuple[float, float] = (0.0, 1.0),
               rgb: bool = True, angle: float = 0.0) -> Tuple[np.ndarray, np.ndarray]:
    """Warp one crop of a BGR uint8 image into the model input and convert it to the input's type.

    `box` is a crop box (from `crop_boxes`, so already of the model's aspect) in image px, turned by `angle`
    radians about its centre (see the module docstring). Each uint8
    value v becomes lo + (hi - lo) * v / 255 for `pixel_range` = (lo, hi), then is quantised with `quant`
    (None: float32 input). One bilinear `cv2.warpAffine` with a black border, then one `cv2.LUT` (skipped
    when the conversion is the identity), because the conversion of a uint8 pixel has only 256 results.
    Returns the (1, H, W, 3) tensor and the 2x3 image -> input affine map.
    """
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        raise ValueError(f"image must be an HxWx3 uint8 BGR array, got {image.dtype} {image.shape}")
    angles = None if angle == 0.0 else (angle,)
    affine = crop_affine(np.asarray(box, dtype=np.float64).reshape(1, 4), (input_hw[1], input_hw[0]), angles)[0]
    warped = cv2.warpAffine(image, affine, (int(input_hw[1]), int(input_hw[0])), flags=cv2.INTER_LINEAR,
                            borderMode=cv2.BORDER_CONSTANT, borderValue=(0, 0, 0))
    if rgb:
        warped = cv2.cvtColor(warped, cv2.COLOR_BGR2RGB)
    table = _lookup(quant, tuple(pixel_range))
    if table is not None:
        warped = cv2.LUT(warped, table)
    return warped[None], affine
