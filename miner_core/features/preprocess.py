"""Backbone input preprocessing: resize the shorter side and centre-crop to the model size, optional
masking, ImageNet normalisation.

Frames: images are (H, W, 3) uint8 RGB arrays, row = y (down), column = x (right); tensors are
(B, 3, S, S) float32. An image already S x S is not resampled. Masking sets background pixels to the
ImageNet mean colour, i.e. exactly 0 after normalisation (the stand-in backbone reads the silhouette back
from that).
"""

from __future__ import annotations

import cv2
import numpy as np
import torch
from numpy.typing import NDArray

from miner_core.errors import InputError

IMAGENET_MEAN = np.array([0.485, 0.456, 0.406])
IMAGENET_STD = np.array([0.229, 0.224, 0.225])
MEAN_RGB_U8 = tuple(round(255 * float(v)) for v in IMAGENET_MEAN)


def resize_crop(img: NDArray, size: int, nearest: bool = False) -> NDArray:
    """(H, W[, C]) -> (size, size[, C]): shorter side to ``size`` (area / bilinear, or nearest for masks),
    then the centre crop. Returned unchanged when already ``size`` x ``size``."""
    h, w = img.shape[:2]
    if (h, w) == (size, size):
        return img
    if min(h, w) < 1:
        raise InputError("image", f"empty image of shape {img.shape}")
    scale = size / min(h, w)
    nh, nw = max(size, round(h * scale)), max(size, round(w * scale))
    interp = cv2.INTER_NEAREST if nearest else (cv2.INTER_AREA if scale < 1 else cv2.INTER_LINEAR)
    src = img.astype(np.uint8) if img.dtype == bool else img
    r = cv2.resize(src, (nw, nh), interpolation=interp)
    y0, x0 = (nh - size) // 2, (nw - size) // 2
    out = r[y0 : y0 + size, x0 : x0 + size]
    return out.astype(bool) if img.dtype == bool else out


def apply_mask(img: NDArray[np.uint8], mask: NDArray[np.bool_]) -> NDArray[np.uint8]:
    """Background pixels (mask False) set to the (rounded) ImageNet mean colour, for pictures; the
    backbone input is masked exactly by :func:`to_tensor`."""
    if img.shape[:2] != mask.shape:
        raise InputError("mask", f"mask of shape {mask.shape} does not match image of shape {img.shape[:2]}")
    out = img.copy()
    out[~mask] = MEAN_RGB_U8
    return out


# (256, 3) float32: each uint8 level's normalised value per channel, ``(level / 255 - mean) / std`` computed in
# float64 and rounded once, so that the lookup gives exactly what the float64 formula rounded to float32 gives
_NORMALISED_LEVELS = ((np.arange(256, dtype=np.float64)[:, None] / 255.0 - IMAGENET_MEAN) / IMAGENET_STD).astype(
    np.float32
)


def to_tensor(images: list[NDArray[np.uint8]], masks: list[NDArray[np.bool_] | None] | None = None) -> torch.Tensor:
    """List of (S, S, 3) uint8 RGB -> (B, 3, S, S) float32, ``(x / 255 - mean) / std`` (ImageNet). Where a
    mask is given, its background is set to exactly 0 (the mean colour); no uint8 pixel maps to exactly 0
    in every channel, so the silhouette can be read back as ``x != 0``.

    The normalisation is a per-channel lookup of the 256 levels (computed in float64 once), written straight
    into the channel-first output: equal to the float64 formula rounded to float32, at a fraction of its cost
    (the embedding's 10 augmentations per image go through here)."""
    arr = np.stack(images)
    if arr.dtype != np.uint8:
        raise InputError("image", f"expected (S, S, 3) uint8 RGB, got {arr.dtype}")
    if masks is not None and len(masks) != len(images):
        raise InputError("masks", f"{len(masks)} masks for {len(images)} images")
    out = np.empty((arr.shape[0], 3, arr.shape[1], arr.shape[2]), np.float32)
    for c in range(3):
        out[:, c] = _NORMALISED_LEVELS[arr[..., c], c]
    if masks is not None:
        for i, m in enumerate(masks):
            if m is None:
                continue
            if m.shape != arr.shape[1:3]:
                raise InputError("mask", f"mask of shape {m.shape} does not match image of shape {arr.shape[1:3]}")
            out[i][:, ~m] = 0.0
    return torch.from_numpy(out)


def crop_frame(height: int, width: int, size: int) -> tuple[float, float, float, float]:
    """The axis-aligned map of :func:`resize_crop`: ``(sx, sy, x0, y0)`` such that a model-input pixel
    (u, v) is the original pixel ``((u + x0 + 0.5) / sx - 0.5, (v + y0 + 0.5) / sy - 0.5)`` (pixel centres
    at integers in both frames)."""
    if (height, width) == (size, size):
        return 1.0, 1.0, 0.0, 0.0
    scale = size / min(height, width)
    nh, nw = max(size, round(height * scale)), max(size, round(width * scale))
    return nw / width, nh / height, float((nw - size) // 2), float((nh - size) // 2)


def to_original(uv: NDArray[np.float64], height: int, width: int, size: int) -> NDArray[np.float64]:
    """(N, 2) model-input pixel coordinates -> (N, 2) coordinates in the original ``height`` x ``width`` image."""
    sx, sy, x0, y0 = crop_frame(height, width, size)
    out = np.asarray(uv, dtype=np.float64).copy()
    out[:, 0] = (out[:, 0] + x0 + 0.5) / sx - 0.5
    out[:, 1] = (out[:, 1] + y0 + 0.5) / sy - 0.5
    return out


def object_box(mask: NDArray[np.bool_], margin: float = 0.1) -> tuple[int, int, int]:
    """A square box around the silhouette: ``(left, top, side)`` in pixels (the box covers pixel columns
    ``left .. left + side - 1``; it may reach outside the image), centred on the silhouette's bounding box,
    its side the longer side of that box plus ``margin`` of it on each side. The whole image's square for an
    empty mask."""
    ys, xs = np.nonzero(mask)
    h, w = mask.shape
    if len(xs) == 0:
        side = max(h, w)
        return (w - side) // 2, (h - side) // 2, side
    bw, bh = int(xs.max() - xs.min() + 1), int(ys.max() - ys.min() + 1)
    side = max(2, round(max(bw, bh) * (1 + 2 * margin)))
    cx, cy = (xs.min() + xs.max() + 1) / 2.0, (ys.min() + ys.max() + 1) / 2.0
    return round(cx - side / 2), round(cy - side / 2), side


def crop_box(img: NDArray, box: tuple[int, int, int], size: int, nearest: bool = False) -> NDArray:
    """The square ``box`` (:func:`object_box`) of ``img`` (H, W[, C]) resized to (size, size[, C]); outside the
    image it is filled with the ImageNet mean colour (images) or False (boolean masks)."""
    left, top, side = box
    h, w = img.shape[:2]
    fill: object = False if img.dtype == bool else MEAN_RGB_U8
    out = np.empty((side, side, *img.shape[2:]), dtype=img.dtype)
    out[...] = fill
    y0, x0 = max(top, 0), max(left, 0)
    y1, x1 = min(top + side, h), min(left + side, w)
    if y1 > y0 and x1 > x0:
        out[y0 - top : y1 - top, x0 - left : x1 - left] = img[y0:y1, x0:x1]
    if side == size:
        return out
    interp = cv2.INTER_NEAREST if nearest else (cv2.INTER_AREA if side > size else cv2.INTER_LINEAR)
    src = out.astype(np.uint8) if img.dtype == bool else out
    r = cv2.resize(src, (size, size), interpolation=interp)
    return r.astype(bool) if img.dtype == bool else r


def box_to_original(uv: NDArray[np.float64], box: tuple[int, int, int], size: int) -> NDArray[np.float64]:
    """(N, 2) model-input pixel coordinates of :func:`crop_box` -> (N, 2) original pixel coordinates (pixel
    centres at integers in both): ``x = left + (u + 0.5) * side / size - 0.5``."""
    left, top, side = box
    out = np.asarray(uv, dtype=np.float64).copy()
    out[:, 0] = left + (out[:, 0] + 0.5) * side / size - 0.5
    out[:, 1] = top + (out[:, 1] + 0.5) * side / size - 0.5
    return out
