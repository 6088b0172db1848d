"""Appearance of synthetic images: procedural surface textures, cluttered backgrounds, occluders and
watermark overlays (the nuisance factors named by the paper: texture, background, occlusion, watermarks).

Textures are functions of the surface point in the object frame, so the same texture seen from two
cameras is consistent; every draw comes from a seeded ``numpy.random.Generator``.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

PATTERNS = ("solid", "stripes", "checker", "waves")
_WATERMARKS = ("(c) stockphoto", "SAMPLE", "shutter images", "www.example.com", "PREVIEW", "(c) 2023 getpix")


@dataclass(frozen=True)
class PartTexture:
    """A procedural texture of one part: two RGB colours in [0, 1] and a pattern over object coordinates."""

    pattern: str
    color_a: tuple[float, float, float]
    color_b: tuple[float, float, float]
    frequency: float
    direction: tuple[float, float, float]
    phase: float

    def evaluate(self, points: NDArray[np.float64]) -> NDArray[np.float64]:
        """(N, 3) object-frame points -> (N, 3) RGB albedo in [0, 1]."""
        a, b = np.asarray(self.color_a), np.asarray(self.color_b)
        if self.pattern == "solid":
            w = np.zeros(len(points))
        elif self.pattern == "stripes":
            w = (np.sin(self.frequency * points @ np.asarray(self.direction) + self.phase) > 0).astype(float)
        elif self.pattern == "checker":
            w = (np.floor(points * self.frequency / np.pi + self.phase).sum(1) % 2).astype(float)
        else:  # waves
            d = np.asarray(self.direction)
            w = 0.5 + 0.5 * np.sin(self.frequency * points @ d + self.phase) * np.cos(
                self.frequency * 0.7 * points @ np.roll(d, 1)
            )
        return (1 - w)[:, None] * a + w[:, None] * b


def random_color(rng: np.random.Generator) -> tuple[float, float, float]:
    """A random RGB colour from a random hue, saturation and value (value >= 0.15)."""
    hsv = np.array([[[rng.uniform(0, 180), rng.uniform(0, 255), rng.uniform(40, 255)]]], dtype=np.float32)
    rgb = cv2.cvtColor(hsv.astype(np.uint8), cv2.COLOR_HSV2RGB)[0, 0] / 255.0
    return (float(rgb[0]), float(rgb[1]), float(rgb[2]))


def random_texture(rng: np.random.Generator) -> PartTexture:
    """A random :class:`PartTexture`."""
    d = rng.normal(size=3)
    d /= np.linalg.norm(d)
    return PartTexture(
        pattern=str(rng.choice(PATTERNS)),
        color_a=random_color(rng),
        color_b=random_color(rng),
        frequency=float(rng.uniform(8.0, 40.0)),
        direction=(float(d[0]), float(d[1]), float(d[2])),
        phase=float(rng.uniform(0, 2 * np.pi)),
    )


def random_background(rng: np.random.Generator, size: int) -> NDArray[np.uint8]:
    """(size, size, 3) uint8 RGB clutter: a gradient, random shapes and lines, noise and a slight blur."""
    c0, c1 = np.array(random_color(rng)), np.array(random_color(rng))
    ramp = np.linspace(0, 1, size)
    ang = rng.uniform(0, 2 * np.pi)
    g = np.cos(ang) * ramp[None, :] + np.sin(ang) * ramp[:, None]
    g = (g - g.min()) / max(np.ptp(g), 1e-9)
    img = ((1 - g)[..., None] * c0 + g[..., None] * c1) * 255
    img = np.ascontiguousarray(img.astype(np.uint8))
    for _ in range(int(rng.integers(4, 14))):
        col = tuple(int(x * 255) for x in random_color(rng))
        kind = rng.integers(0, 4)
        p = rng.integers(-size // 4, size + size // 4, size=4)
        if kind == 0:
            cv2.rectangle(img, (int(p[0]), int(p[1])), (int(p[2]), int(p[3])), col, -1)
        elif kind == 1:
            cv2.circle(img, (int(p[0]), int(p[1])), int(rng.integers(2, size // 3)), col, -1)
        elif kind == 2:
            cv2.line(img, (int(p[0]), int(p[1])), (int(p[2]), int(p[3])), col, int(rng.integers(1, 4)))
        else:
            pts = rng.integers(0, size, size=(int(rng.integers(3, 6)), 2)).astype(np.int32)
            cv2.fillPoly(img, [pts], col)
    noise = rng.normal(0, rng.uniform(2, 12), size=img.shape)
    img = np.clip(img.astype(np.float64) + noise, 0, 255).astype(np.uint8)
    return np.asarray(cv2.GaussianBlur(img, (3, 3), 0), dtype=np.uint8)


def random_occluder(rng: np.random.Generator, size: int, mask: NDArray[np.bool_]) -> NDArray[np.bool_]:
    """(size, size) mask of one random ellipse or bar placed over the object's bounding box."""
    occ = np.zeros((size, size), np.uint8)
    ys, xs = np.nonzero(mask)
    if len(xs) == 0:
        return occ.astype(bool)
    cx = int(rng.integers(xs.min(), xs.max() + 1))
    cy = int(rng.integers(ys.min(), ys.max() + 1))
    span = max(int(xs.max() - xs.min()), int(ys.max() - ys.min()), 4)
    if rng.random() < 0.5:
        axes = (int(rng.integers(span // 8 + 1, span // 3 + 2)), int(rng.integers(span // 8 + 1, span // 3 + 2)))
        cv2.ellipse(occ, (cx, cy), axes, float(rng.uniform(0, 180)), 0, 360, 1, -1)
    else:
        half = int(rng.integers(span // 16 + 1, span // 6 + 2))
        if rng.random() < 0.5:
            cv2.rectangle(occ, (cx - half, 0), (cx + half, size - 1), 1, -1)
        else:
            cv2.rectangle(occ, (0, cy - half), (size - 1, cy + half), 1, -1)
    return occ.astype(bool)


def draw_watermark(rng: np.random.Generator, img: NDArray[np.uint8]) -> str:
    """Blend a random watermark text over ``img`` in place (near the centre); returns the text."""
    size = img.shape[0]
    text = str(rng.choice(_WATERMARKS))
    scale = size / 256 * rng.uniform(0.6, 1.0)
    layer = img.copy()
    (tw, th), _ = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, 1)
    x = int(np.clip((size - tw) / 2 + rng.uniform(-0.2, 0.2) * size, 0, max(size - tw, 0)))
    y = int(np.clip(size / 2 + rng.uniform(-0.3, 0.3) * size, th, size - 1))
    col = (255, 255, 255) if rng.random() < 0.7 else (30, 30, 30)
    cv2.putText(layer, text, (x, y), cv2.FONT_HERSHEY_SIMPLEX, scale, col, max(1, size // 128), cv2.LINE_AA)
    alpha = rng.uniform(0.5, 0.8)
    img[:] = (alpha * layer + (1 - alpha) * img).astype(np.uint8)
    return text
