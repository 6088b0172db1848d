"""Putting the object at the world origin: given cameras whose world frame is anyone's (a calibration rig,
an SfM run), the reconstruction's field is a cube centred at the origin, so the origin must lie inside the
object.

:func:`silhouette_centre` is the point nearest (least squares) to the rays through each silhouette's
bounding-box centre: where the cameras look at the object. :func:`shift_cameras` moves the world origin to
a point ``c`` (``x' = x - c``): with ``x_cam = R x + t = R x' + (R c + t)`` each camera keeps its rotation
and intrinsics and its translation becomes ``t' = R c + t`` (OpenCV, world-to-camera). Shifting by ``-c``
undoes it.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

from miner_core.errors import InputError
from miner_core.geometry.cameras import Camera


def silhouette_centre(masks: Sequence[NDArray[np.bool_]], cameras: Sequence[Camera]) -> NDArray[np.float64]:
    """The world point (3,) nearest in the least-squares sense to the viewing rays through the centres of the
    silhouettes' bounding boxes (``masks`` (H, W) bool, ``cameras`` OpenCV world-to-camera, one per mask).

    Raises InputError when fewer than two masks are non-empty or the rays are (nearly) parallel.
    """
    A = np.zeros((3, 3))
    b = np.zeros(3)
    used = 0
    for m, cam in zip(masks, cameras, strict=True):
        ys, xs = np.nonzero(m)
        if len(xs) == 0:
            continue
        uv1 = np.array([(xs.min() + xs.max()) / 2.0, (ys.min() + ys.max()) / 2.0, 1.0])
        d_cam = np.linalg.solve(cam.K, uv1)
        d = cam.R.T @ d_cam
        d /= np.linalg.norm(d)
        o = -cam.R.T @ cam.t  # camera centre in the world
        P = np.eye(3) - np.outer(d, d)  # projector orthogonal to the ray
        A += P
        b += P @ o
        used += 1
    if used < 2:
        raise InputError("masks", f"{used} non-empty silhouettes: cannot locate the object (need 2)")
    if np.linalg.cond(A) > 1e8:
        raise InputError("cameras", "the viewing rays are parallel: cannot locate the object")
    return np.asarray(np.linalg.solve(A, b), np.float64)


def shift_cameras(cameras: Sequence[Camera], centre: NDArray[np.float64]) -> list[Camera]:
    """The cameras in the world frame whose origin is ``centre`` (module docstring): ``t' = R c + t``."""
    c = np.asarray(centre, np.float64)
    return [Camera(R=cam.R, t=cam.R @ c + cam.t, K=cam.K, width=cam.width, height=cam.height) for cam in cameras]


def pixel_scale_matrix(sx: float, sy: float) -> NDArray[np.float64]:
    """The 3 x 3 map of pixel coordinates under a resize by ``(sx, sy)`` with pixel centres at integers
    (an image of width W spans ``[-0.5, W - 0.5]``): ``u' = sx (u + 0.5) - 0.5``, likewise ``v``.
    ``K' = A @ K`` is the camera of the resized image."""
    return np.array([[sx, 0.0, 0.5 * sx - 0.5], [0.0, sy, 0.5 * sy - 0.5], [0.0, 0.0, 1.0]])


def working_size(width: int, height: int, max_side: int | None) -> tuple[int, int]:
    """The resize policy of reconstruction: the image's own size when its longer side is at most
    ``max_side`` (or ``max_side`` is None), else scaled so that the longer side is ``max_side`` (aspect kept,
    sides rounded, at least 1 px)."""
    if max_side is None or max(width, height) <= max_side:
        return width, height
    s = max_side / max(width, height)
    return max(1, round(width * s)), max(1, round(height * s))


def rescale_camera(cam: Camera, width: int, height: int) -> Camera:
    """``cam`` for its image resized to ``width`` x ``height`` (same pose; K mapped by
    :func:`pixel_scale_matrix`)."""
    A = pixel_scale_matrix(width / cam.width, height / cam.height)
    return Camera(R=cam.R, t=cam.t, K=A @ cam.K, width=width, height=height)
