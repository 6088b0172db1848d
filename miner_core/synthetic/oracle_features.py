"""Oracle inputs with known structure for the features stage (independent of any backbone).

- :func:`part_features`: dense features made from the synthetic part masks -- a one-hot part id per cell
  (the majority id of the cell's pixels, 0 = background) plus Gaussian noise -- and a saliency equal to
  the cell's foreground fraction, on the same (patch, stride) grid a ViT would use.
- :func:`keypoint_recovery`: the share of visible parts whose projection has a co-part keypoint within
  ``tolerance`` pixels.
- :func:`mixture_embeddings`: embeddings drawn around random unit centres (known clusters).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from miner_core.errors import InputError
from miner_core.features.grid import cell_means
from miner_core.synthetic.scene import ImageTruth, Scene


def part_features(
    scene: Scene, images: list[ImageTruth], patch: int, stride: int, noise: float, rng: np.random.Generator
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Dense oracle features (F, h, w, P + 1) and saliency (F, h, w) of one instance's images."""
    if not images or images[0].instance is None:
        raise InputError("images", "need the object images of one instance")
    n_ids = len(scene.truth.instances[images[0].instance].parts) + 1
    feats, sals = [], []
    for im in images:
        parts = cv2.imread(str(scene.path(im.part_mask)), cv2.IMREAD_GRAYSCALE)
        if parts is None:
            raise InputError(scene.path(im.part_mask), "missing or unreadable part mask")
        frac = cell_means(np.eye(n_ids)[np.minimum(parts, n_ids - 1)], patch, stride)
        onehot = np.eye(n_ids)[frac.argmax(-1)]
        feats.append(onehot + noise * rng.normal(size=onehot.shape))
        sals.append(1.0 - frac[..., 0])
    return np.stack(feats), np.stack(sals)


def keypoint_recovery(
    points: NDArray[np.float64], scene: Scene, images: list[ImageTruth], tolerance: float
) -> tuple[float, int]:
    """Share of visible parts (anchor visible) with a keypoint of ``points`` (F, P', 2) within
    ``tolerance`` pixels of the projected part, and the number of visible parts. The projected part is
    the projection of its bounding-box centre (what a box-centre keypoint measures; for a convex part it
    is the anchor), or of the anchor for worlds that do not record centres."""
    hit = total = 0
    for f, im in enumerate(images):
        if im.instance is None:
            raise InputError(im.file, "junk image has no parts")
        parts = scene.truth.instances[im.instance].parts
        ref = np.array([p.center if p.center is not None else p.anchor for p in parts], dtype=np.float64)
        uv = scene.camera(im).project(ref).uv
        kp = points[f][np.isfinite(points[f]).all(1)]
        for p, (_, _, vis) in enumerate(im.keypoints):
            if vis < 0.5:
                continue
            total += 1
            if len(kp) and float(np.min(np.hypot(kp[:, 0] - uv[p, 0], kp[:, 1] - uv[p, 1]))) <= tolerance:
                hit += 1
    return (hit / total if total else 0.0), total


@dataclass(frozen=True)
class Mixture:
    """``embeddings`` (N, D) float32 and their true cluster ``labels`` (N,)."""

    embeddings: NDArray[np.float32]
    labels: NDArray[np.int64]


def mixture_embeddings(n: int, dim: int, clusters: int, noise: float, seed: int = 0, chunk: int = 20000) -> Mixture:
    """``n`` embeddings around ``clusters`` random unit centres, isotropic noise of total norm ~``noise``
    (per coordinate ``noise / sqrt(dim)``), generated in float32 chunks to bound memory."""
    rng = np.random.default_rng(seed)
    centres = rng.normal(size=(clusters, dim)).astype(np.float32)
    centres /= np.linalg.norm(centres, axis=1, keepdims=True)
    labels = rng.integers(0, clusters, size=n)
    X = np.empty((n, dim), np.float32)
    s = np.float32(noise / np.sqrt(dim))
    for a in range(0, n, chunk):
        b = min(n, a + chunk)
        X[a:b] = centres[labels[a:b]] + s * rng.standard_normal(size=(b - a, dim), dtype=np.float32)
    return Mixture(X, labels.astype(np.int64))
