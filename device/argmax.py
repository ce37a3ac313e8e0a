"""The first maximum of each of many small maps, fast on the board's numpy 1.16 too (heatmap peaks and the
feedback's detected peaks both need it)."""
import functools

import cv2
import numpy as np


@functools.lru_cache(maxsize=8)
def _row_origins(m: int, h: int) -> np.ndarray:
    return np.arange(0, m * h, h)


def first_argmax(flat: np.ndarray, h: int, w: int) -> np.ndarray:
    """`flat.argmax(axis=1)` of maps `flat` (M, h * w): each map's first maximum. numpy before 1.22 (the
    board's 1.16) has no vectorised argmax: there it is found as the first row holding the map's maximum
    (OpenCV's row maxima, then a short argmax), then the first column holding it in that row, in half the
    time (19 us against 37 for 17 maps of 64 x 48; with numpy 2 argmax takes 5 us, OpenCV 4's row maxima 76).
    Only float maps go OpenCV's way; NaN is no heatmap value (OpenCV's maximum skips it)."""
    if _VECTORISED_ARGMAX or flat.dtype not in _OPENCV_FLOATS:
        return flat.argmax(axis=1)
    rows = flat.reshape(-1, w)
    row = cv2.reduce(rows, 1, cv2.REDUCE_MAX).reshape(len(flat), h).argmax(axis=1)
    column = rows.take(row + _row_origins(len(flat), h), axis=0).argmax(axis=1)
    row *= w
    row += column
    return row


_VECTORISED_ARGMAX = tuple(int(part) for part in np.__version__.split(".")[:2]) >= (1, 22)
_OPENCV_FLOATS = (np.dtype(np.float32), np.dtype(np.float64))
