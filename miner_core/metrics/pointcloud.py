"""Point-cloud shape metrics: Chamfer distance and F-score (paper Sec. 4).

Conventions:

* ``chamfer`` (the default CD) is the **mean of the two directed mean nearest-neighbour L2 distances**:
  ``CD = (mean_p min_g |p - g| + mean_g min_p |g - p|) / 2``.
* ``chamfer_sum`` is the Pix3D convention, the **sum** of the two directed means (twice ``chamfer``).
* ``F1@tau``: precision = share of predicted points within ``tau`` of the ground truth, recall = share
  of ground-truth points within ``tau`` of the prediction, ``F1 = 2PR / (P + R)`` (0 when both are 0).

Distances are in the units of the inputs; :mod:`miner_core.metrics.shape` first puts both meshes in the
ground truth's normalised frame (bounding box centred, longest side 1).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh
from numpy.typing import NDArray
from scipy.spatial import cKDTree

DEFAULT_TAUS = (0.02, 0.05, 0.1)


@dataclass(frozen=True)
class PointCloudMetrics:
    """Chamfer distances and F-scores between a predicted and a ground-truth point set.

    Attributes:
        chamfer: mean of the two directed mean NN distances.
        chamfer_sum: sum of the two directed mean NN distances (Pix3D).
        precision: {tau: share of predicted points within tau of the truth}.
        recall: {tau: share of true points within tau of the prediction}.
        f1: {tau: F-score}.
    """

    chamfer: float
    chamfer_sum: float
    precision: dict[float, float]
    recall: dict[float, float]
    f1: dict[float, float]


def sample_surface(mesh: trimesh.Trimesh, n: int, seed: int = 0) -> NDArray[np.float64]:
    """(n, 3) points sampled uniformly by area on the mesh surface, seeded."""
    pts, _ = trimesh.sample.sample_surface(mesh, n, seed=seed)
    return np.asarray(pts, dtype=np.float64)


def nearest_distances(a: NDArray[np.float64], b: NDArray[np.float64]) -> NDArray[np.float64]:
    """(len(a),) L2 distance from each point of ``a`` (N, 3) to its nearest point of ``b`` (M, 3)."""
    d, _ = cKDTree(b).query(a, k=1)
    return np.asarray(d, dtype=np.float64)


def fscore(precision: float, recall: float) -> float:
    """Harmonic mean of precision and recall (0 when both are 0)."""
    return 0.0 if precision + recall <= 0 else 2.0 * precision * recall / (precision + recall)


def point_metrics(
    pred: NDArray[np.float64], gt: NDArray[np.float64], taus: tuple[float, ...] = DEFAULT_TAUS
) -> PointCloudMetrics:
    """Chamfer distances and F-scores between point sets ``pred`` (N, 3) and ``gt`` (M, 3)."""
    if len(pred) == 0 or len(gt) == 0:
        raise ValueError("point_metrics needs non-empty point sets")
    d_pg = nearest_distances(pred, gt)
    d_gp = nearest_distances(gt, pred)
    cd_sum = float(d_pg.mean() + d_gp.mean())
    prec = {t: float(np.mean(d_pg < t)) for t in taus}
    rec = {t: float(np.mean(d_gp < t)) for t in taus}
    return PointCloudMetrics(
        chamfer=cd_sum / 2.0,
        chamfer_sum=cd_sum,
        precision=prec,
        recall=rec,
        f1={t: fscore(prec[t], rec[t]) for t in taus},
    )
