"""Seeded image augmentations for embedding pooling (paper Eq. 1): colour jitter, rotation, perspective.

Each draw comes from a ``numpy.random.Generator``; geometric warps are applied to the image and its mask
with the same matrix (image: bilinear, mask: nearest), borders filled with the ImageNet mean colour (the
image) and background (the mask). Pixel frame: x right, y down, the rotation about the image centre.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from miner_core.features.preprocess import MEAN_RGB_U8


@dataclass(frozen=True)
class AugmentConfig:
    """Ranges of the augmentations (defaults follow common colour-jitter / rotation / perspective settings).

    Attributes:
        brightness, contrast, saturation: multiplicative jitter factors drawn from [1 - v, 1 + v].
        hue: hue shift drawn from [-v, v] of a full turn.
        rotation_deg: rotation drawn from [-v, v] degrees.
        perspective: each corner moves by up to this fraction of the image side.
    """

    brightness: float = 0.4
    contrast: float = 0.4
    saturation: float = 0.4
    hue: float = 0.1
    rotation_deg: float = 30.0
    perspective: float = 0.2


def colour_jitter(img: NDArray[np.uint8], rng: np.random.Generator, cfg: AugmentConfig) -> NDArray[np.uint8]:
    """Brightness, contrast, saturation and hue jitter of (H, W, 3) uint8 RGB, in a random order."""
    x = img.astype(np.float32) / 255.0
    ops = rng.permutation(4)
    for op in ops:
        if op == 0:
            x = x * rng.uniform(1 - cfg.brightness, 1 + cfg.brightness)
        elif op == 1:
            m = float(cv2.cvtColor(np.clip(x, 0, 1), cv2.COLOR_RGB2GRAY).mean())
            x = (x - m) * rng.uniform(1 - cfg.contrast, 1 + cfg.contrast) + m
        elif op == 2:
            g = cv2.cvtColor(np.clip(x, 0, 1), cv2.COLOR_RGB2GRAY)[..., None]
            x = (x - g) * rng.uniform(1 - cfg.saturation, 1 + cfg.saturation) + g
        else:
            hsv = cv2.cvtColor(np.clip(x, 0, 1), cv2.COLOR_RGB2HSV)  # H in [0, 360)
            hsv[..., 0] = np.mod(hsv[..., 0] + 360.0 * rng.uniform(-cfg.hue, cfg.hue), 360.0)
            x = cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)
        x = np.clip(x, 0.0, 1.0)
    return np.asarray(np.round(x * 255.0), dtype=np.uint8)


def random_homography(size: tuple[int, int], rng: np.random.Generator, cfg: AugmentConfig) -> NDArray[np.float64]:
    """(3, 3) pixel-to-pixel homography: a rotation about the centre then a random perspective warp."""
    h, w = size
    R = np.eye(3)
    R[:2] = cv2.getRotationMatrix2D(((w - 1) / 2.0, (h - 1) / 2.0), rng.uniform(-cfg.rotation_deg, cfg.rotation_deg), 1)
    src = np.array([[0, 0], [w - 1, 0], [w - 1, h - 1], [0, h - 1]], dtype=np.float32)
    d = cfg.perspective * np.array([w, h])
    inward = np.array([[1, 1], [-1, 1], [-1, -1], [1, -1]])  # each corner moves towards the centre
    dst = (src + inward * rng.uniform(0, 1, size=(4, 2)) * d).astype(np.float32)
    P = cv2.getPerspectiveTransform(src, dst).astype(np.float64)
    return np.asarray(P @ R)


def augment(
    img: NDArray[np.uint8], mask: NDArray[np.bool_] | None, rng: np.random.Generator, cfg: AugmentConfig | None = None
) -> tuple[NDArray[np.uint8], NDArray[np.bool_] | None]:
    """One random augmentation of an (H, W, 3) image and its optional (H, W) mask."""
    cfg = cfg or AugmentConfig()
    h, w = img.shape[:2]
    Hm = random_homography((h, w), rng, cfg)
    out = cv2.warpPerspective(colour_jitter(img, rng, cfg), Hm, (w, h), flags=cv2.INTER_LINEAR, borderValue=MEAN_RGB_U8)
    m = None
    if mask is not None:
        m = cv2.warpPerspective(mask.astype(np.uint8), Hm, (w, h), flags=cv2.INTER_NEAREST, borderValue=0).astype(bool)
    return np.asarray(out, dtype=np.uint8), m
