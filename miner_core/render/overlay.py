"""The reprojected silhouette of a shape drawn over one of its cluster's images.

The mesh is rasterised with the image's estimated camera (OpenCV frame, world-to-camera
``x_cam = R @ x_world + t``, pixel ``K @ x_cam / z`` in the image's own pixel frame) on the CPU; the
silhouette is tinted over the image and its outline drawn, so that a person sees at a glance where the
reconstruction and the photo disagree. :func:`overlay_png` (the service's picture) first shrinks a photo
larger than :data:`OVERLAY_MAX_SIDE` on its longer side, its camera with it: a 6000 x 4500 photo took 21 s and
6 MB of PNG at full size.
"""

from __future__ import annotations

from typing import Any

import cv2
import numpy as np
import trimesh
from numpy.typing import NDArray

from miner_core.errors import InputError
from miner_core.geometry.cameras import Camera
from miner_core.geometry.frame import pixel_scale_matrix, working_size
from miner_core.io.images import resize_image
from miner_core.render.shading import silhouette


def overlay(
    image: NDArray[np.uint8], mesh: trimesh.Trimesh, R: Any, t: Any, K: Any, color: tuple[int, int, int] = (0, 200, 255)
) -> NDArray[np.uint8]:
    """(H, W, 3) ``image`` (in the channel order of ``color``) with the silhouette of ``mesh`` under the
    camera ``R`` (3, 3), ``t`` (3,), ``K`` (3, 3) tinted at 35 % and outlined."""
    h, w = image.shape[:2]
    cam = Camera(
        R=np.asarray(R, np.float64), t=np.asarray(t, np.float64), K=np.asarray(K, np.float64), width=w, height=h
    )
    mask = silhouette(np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces, np.int64), cam)
    tint = np.array(color, np.float64)
    out = image.astype(np.float64)
    out[mask] = 0.65 * out[mask] + 0.35 * tint
    out8 = np.ascontiguousarray(out.round().clip(0, 255).astype(np.uint8))
    contours, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    cv2.drawContours(out8, contours, -1, tuple(int(c) for c in tint), 1, cv2.LINE_AA)
    return out8


OVERLAY_MAX_SIDE = 1024
"""The longer side, in pixels, of the pictures :func:`overlay_png` draws."""


def overlay_png(
    image_bytes: bytes,
    mesh: trimesh.Trimesh,
    R: Any,
    t: Any,
    K: Any,
    color: tuple[int, int, int] = (0, 200, 255),
    max_side: int | None = OVERLAY_MAX_SIDE,
) -> bytes:
    """PNG bytes of the image (decoded from ``image_bytes``) with :func:`overlay` (``color`` is RGB), at most
    ``max_side`` pixels on its longer side (None: as it is; ``K`` is in the image's own pixels either way)."""
    arr = cv2.imdecode(np.frombuffer(image_bytes, np.uint8), cv2.IMREAD_COLOR)
    if arr is None:
        raise InputError("image", "not decodable")
    h, w = arr.shape[:2]
    nw, nh = working_size(w, h, max_side)
    if (nw, nh) != (w, h):
        arr = resize_image(np.asarray(arr, np.uint8), (nw, nh))
        K = pixel_scale_matrix(nw / w, nh / h) @ np.asarray(K, np.float64)
    out8 = overlay(np.asarray(arr, dtype=np.uint8), mesh, R, t, K, color[::-1])  # OpenCV's BGR
    ok, buf = cv2.imencode(".png", out8)
    if not ok:
        raise RuntimeError("PNG encoding failed")
    return bytes(buf.tobytes())
