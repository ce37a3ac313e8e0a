"""Axis-aligned boxes (x0, y0, x1, y1) in px: pairwise IoU and greedy non-maximum suppression, the one copy
the detector (its candidates) and the crop tracker (its detections by box, its posed crops by skeleton) share.

Both work pair by pair in Python floats: boxes per call are few (crops, feedback persons, the detector's
candidates above its score threshold), and there numpy's per-call cost dominates (IoU: 6 us against 26 for
one pair, 26 against 32 at 6 x 6; 54 against 36 at 10 x 10). Suppression compares each candidate only with
the boxes already kept, so it stays cheap for a few dozen candidates.
"""
import math
from typing import Callable, List, Optional, Sequence

import numpy as np


def as_boxes(boxes: np.ndarray, name: str) -> np.ndarray:
    """`boxes` as a float64 (N, 4) array, or ValueError naming `name`."""
    boxes = np.asarray(boxes, dtype=np.float64)
    if boxes.ndim != 2 or boxes.shape[1] != 4:
        raise ValueError(f"{name} must have shape (N, 4) as x0, y0, x1, y1, got {boxes.shape}")
    return boxes


def area(box: Sequence[float]) -> float:
    """Area of a box (x0, y0, x1, y1), 0 unless positive and finite (empty, inverted, NaN, infinite)."""
    size = (box[2] - box[0]) * (box[3] - box[1])
    return size if 0 < size < math.inf else 0.0


def _iou_pair(a: Sequence[float], area_a: float, b: Sequence[float], area_b: float) -> float:
    width = (a[2] if a[2] < b[2] else b[2]) - (a[0] if a[0] > b[0] else b[0])
    height = (a[3] if a[3] < b[3] else b[3]) - (a[1] if a[1] > b[1] else b[1])
    if area_a and area_b and width > 0 and height > 0:
        inter = width * height
        return inter / (area_a + area_b - inter)
    return 0.0


def iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Pairwise intersection over union (Na, Nb) of two box arrays; 0 for a pair that does not overlap and
    for a box without area (see `area`)."""
    rows_a, rows_b = as_boxes(a, "a").tolist(), as_boxes(b, "b").tolist()
    return np.array(iou_rows(rows_a, rows_b)).reshape(len(rows_a), len(rows_b))


def iou_rows(a: Sequence[Sequence[float]], b: Sequence[Sequence[float]]) -> List[List[float]]:
    """`iou` of boxes given as rows of Python floats, as rows of Python floats (for callers that stay in them)."""
    sized_b = [(box, area(box)) for box in b]
    return [[_iou_pair(box_a, area_a, box_b, area_b) for box_b, area_b in sized_b]
            for box_a, area_a in ((box, area(box)) for box in a)]


def suppress(scores: np.ndarray, overlap: Callable[[int, int], float], max_overlap: float,
             max_count: Optional[int] = None) -> np.ndarray:
    """Indices greedy non-maximum suppression keeps, best score first (ties: lower index): a candidate is
    dropped when `overlap(candidate, kept)` > `max_overlap` for a better kept one; at most `max_count` are
    kept (None: no limit). `overlap` is asked only of pairs with a kept index, so it may compute lazily."""
    scores = np.asarray(scores, dtype=np.float64).reshape(-1)
    kept: List[int] = []
    limit = len(scores) if max_count is None else max_count
    for index in np.argsort(-scores, kind="stable").tolist():
        if len(kept) >= limit:
            break
        if all(overlap(index, other) <= max_overlap for other in kept):
            kept.append(index)
    return np.asarray(kept, dtype=np.int64)


def nms(boxes: np.ndarray, scores: np.ndarray, max_iou: float, max_count: Optional[int] = None) -> np.ndarray:
    """`suppress` by IoU: a box is dropped when it overlaps a better kept box by IoU > `max_iou`."""
    boxes = as_boxes(boxes, "boxes")
    scores = np.asarray(scores, dtype=np.float64).reshape(-1)
    if len(scores) != len(boxes):
        raise ValueError(f"nms needs one score per box, got {len(scores)} scores for {len(boxes)} boxes")
    rows = boxes.tolist()
    sizes = [area(box) for box in rows]
    return suppress(scores, lambda a, b: _iou_pair(rows[a], sizes[a], rows[b], sizes[b]), max_iou, max_count)
