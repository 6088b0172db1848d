"""One pixel frame for a cluster whose photos differ in size: photos of one object from several cameras, or
images found on the web, rarely share one size, and the reconstruction works on a stack of masks of one
size (``W`` x ``H``).

:func:`common_size` picks the frame: the size that the most images have; when no two images share one, the
size of the image whose aspect ratio is the median; shrunk, aspect kept, to at most :data:`COMMON_MAX_SIDE`
pixels on the longer side. Every other image is *fitted* into it
(:func:`fit_image`): cropped to the frame's aspect ratio by the largest window that fits in the photo,
centred on the mask's bounding box as far as the photo allows, then resized to ``W`` x ``H``. Cropping, not
padding: a padded pixel would read as background and carve the object where the photo does not see it,
while a cropped-away part of the object is what the reconstruction already handles for an object cut by a
photo's border (a voxel that projects outside a view is not carved by it, and the field trains only on
pixels inside the view).

:attr:`Fit.to_common` (3, 3) maps the photo's pixel coordinates (pixel centres at integers, an image of
width ``w`` spanning ``[-0.5, w - 0.5]``) into the frame's: ``u' = sx (u - x0 + 0.5) - 0.5``, likewise
``v``, so a camera ``K`` of the photo is ``to_common @ K`` in the frame and a camera of the frame is
``inv(to_common) @ K`` in the photo (:func:`camera_to_photo`).
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from miner_core.geometry.cameras import Camera
from miner_core.geometry.frame import pixel_scale_matrix, working_size
from miner_core.io.images import resize_image, resize_mask

COMMON_MAX_SIDE = 1024
"""The longer side, in pixels, of a cluster's common frame at most: the reconstruction works at 160 px, the
point tracks at 640 and the co-part stage at 224, and a cluster of 24 photos of 4000 x 3000 px held 0.9 GB of
pixels at full size."""


@dataclass(frozen=True)
class Fit:
    """How a photo of ``size`` (w, h) enters the common frame: the window ``crop`` (x0, y0, width, height;
    photo pixels) resized to the frame, and the (3, 3) pixel map ``to_common``."""

    size: tuple[int, int]
    crop: tuple[int, int, int, int]
    to_common: NDArray[np.float64]


def common_size(sizes: Sequence[tuple[int, int]], max_side: int | None = COMMON_MAX_SIDE) -> tuple[int, int]:
    """The frame's (w, h) for images of ``sizes`` (module docstring); the first such image's on a tie, at most
    ``max_side`` on the longer side (None: as it is)."""
    size, n = Counter(sizes).most_common(1)[0]
    if n == 1 and len(sizes) > 1:
        aspects = [w / h for w, h in sizes]
        size = sizes[aspects.index(sorted(aspects)[(len(aspects) - 1) // 2])]
    return working_size(size[0], size[1], max_side)


def fit_image(size: tuple[int, int], mask: NDArray[np.bool_], frame: tuple[int, int]) -> Fit:
    """The fit of a photo of ``size`` (w, h) with its (h, w) ``mask`` into a ``frame`` of (W, H) (module
    docstring)."""
    w, h = size
    fw, fh = frame
    if w * fh >= h * fw:  # wider than the frame: crop the width
        cw, ch = min(w, max(1, round(h * fw / fh))), h
    else:
        cw, ch = w, min(h, max(1, round(w * fh / fw)))
    ys, xs = np.nonzero(mask)
    cx, cy = ((xs.min() + xs.max()) / 2, (ys.min() + ys.max()) / 2) if len(xs) else ((w - 1) / 2, (h - 1) / 2)
    x0 = int(np.clip(round(cx - (cw - 1) / 2), 0, w - cw))
    y0 = int(np.clip(round(cy - (ch - 1) / 2), 0, h - ch))
    shift = np.array([[1.0, 0.0, -x0], [0.0, 1.0, -y0], [0.0, 0.0, 1.0]])
    return Fit(size, (x0, y0, cw, ch), pixel_scale_matrix(fw / cw, fh / ch) @ shift)


def fit_pixels(arr: NDArray, fit: Fit, frame: tuple[int, int], mask: bool = False) -> NDArray:
    """An (h, w[, C]) image of the photo (or its bool mask) in the (W, H) ``frame``: the crop resized, by area
    when shrinking, bilinear when growing; a mask by its area fraction at 0.5."""
    x0, y0, cw, ch = fit.crop
    src = arr[y0 : y0 + ch, x0 : x0 + cw]
    return resize_mask(src, frame) if mask else resize_image(src, frame)


def points_to_common(points: NDArray[np.float64], fit: Fit) -> NDArray[np.float64]:
    """(..., 2) photo pixels -> the frame's (NaN stays NaN)."""
    A = fit.to_common
    return np.asarray(points * A[[0, 1], [0, 1]] + A[:2, 2], np.float64)


def camera_to_common(cam: Camera, fit: Fit, frame: tuple[int, int]) -> Camera:
    """A camera of the photo as the frame's (same pose)."""
    return Camera(R=cam.R, t=cam.t, K=fit.to_common @ cam.K, width=frame[0], height=frame[1])


def camera_to_photo(cam: Camera, fit: Fit) -> Camera:
    """A camera of the frame as the photo's (same pose)."""
    K = np.asarray(np.linalg.solve(fit.to_common, cam.K), np.float64)
    return Camera(R=cam.R, t=cam.t, K=K, width=fit.size[0], height=fit.size[1])
