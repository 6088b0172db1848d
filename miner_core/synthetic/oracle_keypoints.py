"""Oracle keypoints from the synthetic world's ground truth, corrupted like real co-part keypoints.

The projected part anchors of each image (``truth.json`` keypoints), with Gaussian pixel noise, the
world's visibility (occlusion by other parts, out of frame) further thinned by random drops, and a share
of outliers replaced by uniformly random pixels inside the object's silhouette bounding box. Used by the
geometry benchmark to measure factorization and bundle adjustment without the features stage.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from miner_core.io.images import read_mask
from miner_core.synthetic.scene import ImageTruth, Scene


@dataclass(frozen=True)
class OracleKeypoints:
    """``points`` (F, P, 2) with NaN where missing, ``outlier`` (F, P) True where an entry was replaced."""

    points: NDArray[np.float64]
    outlier: NDArray[np.bool_]

    @property
    def visible(self) -> NDArray[np.bool_]:
        return np.asarray(np.all(np.isfinite(self.points), axis=2))


def corrupt_keypoints(
    scene: Scene,
    images: list[ImageTruth],
    rng: np.random.Generator,
    noise_px: float = 2.0,
    drop: float = 0.2,
    outliers: float = 0.05,
) -> OracleKeypoints:
    """Corrupted keypoints of ``images`` (all of one instance); see the module docstring."""
    kp = np.array([im.keypoints for im in images], dtype=np.float64)  # (F, P, 3)
    pts = kp[..., :2] + rng.normal(0.0, noise_px, size=kp[..., :2].shape)
    vis = (kp[..., 2] > 0.5) & (rng.random(kp.shape[:2]) >= drop)
    out = vis & (rng.random(kp.shape[:2]) < outliers)
    for f, im in enumerate(images):
        ys, xs = np.nonzero(read_mask(scene.path(im.mask)))
        for p in np.nonzero(out[f])[0]:
            pts[f, p] = [rng.uniform(xs.min(), xs.max()), rng.uniform(ys.min(), ys.max())]
    pts[~vis] = np.nan
    return OracleKeypoints(points=pts, outlier=out)
