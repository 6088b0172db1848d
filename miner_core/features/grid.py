"""The patch grid of dense features: cell layout, centres and per-cell means.

A grid of ``patch`` x ``patch`` cells at ``stride`` over an H x W image has ``(H - patch) // stride + 1``
rows and ``(W - patch) // stride + 1`` columns; cell (r, c) covers pixels ``r * stride ..
r * stride + patch - 1`` (rows) and likewise for columns, and its centre is
``(c * stride + (patch - 1) / 2, r * stride + (patch - 1) / 2)`` in (u, v) = (x right, y down), pixel
centres at integers.
"""

from __future__ import annotations

import cv2
import numpy as np
from numpy.typing import NDArray


def grid_shape(height: int, width: int, patch: int, stride: int) -> tuple[int, int]:
    """(rows, columns) of the grid."""
    return (height - patch) // stride + 1, (width - patch) // stride + 1


def cell_centres(
    index: NDArray[np.floating] | NDArray[np.integer] | float, patch: int, stride: int
) -> NDArray[np.float64]:
    """Pixel coordinate of the centre of cell ``index`` (a row or column index, fractional allowed)."""
    return np.asarray(np.asarray(index, dtype=np.float64) * stride + (patch - 1) / 2.0)


def cell_means(a: NDArray[np.floating], patch: int, stride: int) -> NDArray[np.float64]:
    """(H, W[, C]) -> (h, w[, C]) means over the grid's cells, by integral images."""
    arr = np.asarray(a, dtype=np.float64)
    squeeze = arr.ndim == 2
    if squeeze:
        arr = arr[..., None]
    H, W, C = arr.shape
    h, w = grid_shape(H, W, patch, stride)
    r, c = np.arange(h) * stride, np.arange(w) * stride
    out = np.empty((h, w, C))
    for k in range(C):
        ii = cv2.integral(np.ascontiguousarray(arr[..., k]))
        out[..., k] = (
            ii[r[:, None] + patch, c[None, :] + patch]
            - ii[r[:, None], c[None, :] + patch]
            - ii[r[:, None] + patch, c[None, :]]
            + ii[r[:, None], c[None, :]]
        ) / (patch * patch)
    return out[..., 0] if squeeze else out
