"""Mesh-to-mesh evaluation as in the paper: normalise by the ground truth, align by CPD, CD and F1.

Steps of :func:`evaluate_shape`:

1. Both meshes are moved and scaled by the **ground truth's** frame: its bounding box centred at the
   origin, its longest side 1.
2. ``n_points`` points (10k by default) are sampled uniformly on each surface (seeded).
3. Unless ``align=False``, the predicted points are aligned to the true ones by a similarity (rotation,
   translation, uniform scale) found by multi-start CPD (:mod:`miner_core.metrics.alignment`).
4. CD (mean of the two directed means), CD (Pix3D sum) and F1 at tau in {0.02, 0.05, 0.1}.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import trimesh
from numpy.typing import NDArray

from miner_core.metrics.alignment import SimilarityTransform, align_multistart
from miner_core.metrics.pointcloud import DEFAULT_TAUS, PointCloudMetrics, point_metrics, sample_surface

F1_TAU = 0.05


@dataclass(frozen=True)
class ShapeMetrics:
    """Result of :func:`evaluate_shape`.

    Attributes:
        cd: Chamfer distance, mean of the two directed means (GT-normalised units).
        cd_sum: Chamfer distance, Pix3D convention (sum of the two directed means).
        f1: F-score at tau = 0.05.
        f1_at / precision_at / recall_at: by tau.
        aligned: whether a CPD alignment was applied.
        transform: the similarity applied to the prediction (in the normalised frame).
    """

    cd: float
    cd_sum: float
    f1: float
    f1_at: dict[float, float]
    precision_at: dict[float, float]
    recall_at: dict[float, float]
    aligned: bool
    transform: SimilarityTransform = field(default_factory=SimilarityTransform.identity)

    def to_json(self) -> dict[str, Any]:
        """JSON-ready dict with keys ``cd``, ``cd_sum``, ``f1``, ``f1_at`` {"0.02", ...}, ..."""

        def keyed(d: dict[float, float]) -> dict[str, float]:
            return {f"{k:g}": v for k, v in d.items()}

        return {
            "cd": self.cd,
            "cd_sum": self.cd_sum,
            "f1": self.f1,
            "f1_at": keyed(self.f1_at),
            "precision_at": keyed(self.precision_at),
            "recall_at": keyed(self.recall_at),
            "aligned": self.aligned,
            "transform": {"s": self.transform.s, "R": self.transform.R.tolist(), "t": self.transform.t.tolist()},
        }


def gt_normalisation(gt: trimesh.Trimesh) -> tuple[NDArray[np.float64], float]:
    """(centre (3,), scale) that put ``gt``'s bounding box at the origin with longest side 1."""
    lo, hi = np.asarray(gt.bounds[0]), np.asarray(gt.bounds[1])
    longest = float(np.max(hi - lo))
    if longest <= 0:
        raise ValueError("ground-truth mesh has a zero-size bounding box")
    return (lo + hi) / 2.0, 1.0 / longest


def evaluate_shape(
    pred: trimesh.Trimesh,
    gt: trimesh.Trimesh,
    align: bool = True,
    n_points: int = 10_000,
    seed: int = 0,
    taus: tuple[float, ...] = DEFAULT_TAUS,
) -> ShapeMetrics:
    """Score ``pred`` against ``gt`` (steps in the module docstring)."""
    if F1_TAU not in taus:
        taus = (*taus, F1_TAU)
    center, scale = gt_normalisation(gt)
    p = (sample_surface(pred, n_points, seed=seed) - center) * scale
    g = (sample_surface(gt, n_points, seed=seed + 1) - center) * scale
    T = SimilarityTransform.identity()
    if align:
        T = align_multistart(g, p, seed=seed).transform
        p = T.apply(p)
    m: PointCloudMetrics = point_metrics(p, g, taus)
    return ShapeMetrics(
        cd=m.chamfer,
        cd_sum=m.chamfer_sum,
        f1=m.f1[F1_TAU],
        f1_at=m.f1,
        precision_at=m.precision,
        recall_at=m.recall,
        aligned=align,
        transform=T,
    )
