"""Camera metrics: rotation error after aligning the estimated set to the truth, and silhouette IoU.

Estimated cameras live in their own world frame (SfM recovers poses up to a similarity), so rotations
are compared after the best global rotation ``A``: with world-to-camera rotations, ``R_est_i ~ R_gt_i A``
for all i, and ``A`` is the orthogonal Procrustes solution of ``sum_i R_gt_i^T R_est_i``. Orthographic
factorization leaves a depth-reversal (reflection) ambiguity: with ``allow_reflection`` the reflected
set ``F R_est F`` (F = diag(1, 1, -1)) is aligned too and the better of the two is kept.

The least-squares ``A`` lets one badly placed view turn every other view's error: on the dino's mined
cluster, one view 97 deg off put each of the ten others 5-6 deg off, where their own error is 0.1-1.7 deg.
With ``robust``, ``A`` is the least-median one instead (Rousseeuw's least median of squares over the
candidates ``R_gt_i^T R_est_i``, each view's own alignment, and the least-squares one), then refined by
Procrustes over the views at or below that median where that lowers it: the median error of the views
the set places well, and each misplaced view's own error.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from miner_core.geometry.cameras import rotation_angle_deg

_F = np.diag([1.0, 1.0, -1.0])


@dataclass(frozen=True)
class RotationAlignment:
    """Per-image rotation errors (degrees) after alignment, the global rotation and whether the
    reflected solution was used."""

    errors_deg: NDArray[np.float64]
    A: NDArray[np.float64]
    reflected: bool

    @property
    def median_deg(self) -> float:
        return float(np.median(self.errors_deg))

    @property
    def mean_deg(self) -> float:
        return float(np.mean(self.errors_deg))


def project_to_so3(M: NDArray[np.float64]) -> NDArray[np.float64]:
    """Nearest rotation (Frobenius) to a 3x3 matrix, by SVD in float64."""
    U, _, Vt = np.linalg.svd(np.asarray(M, dtype=np.float64))
    D = np.diag([1.0, 1.0, np.linalg.det(U @ Vt)])
    return np.asarray(U @ D @ Vt)


def _errors(R_est: NDArray[np.float64], R_gt: NDArray[np.float64], A: NDArray[np.float64]) -> NDArray[np.float64]:
    """(N,) degrees between each ``R_est_i A^T`` and ``R_gt_i``."""
    return np.array([rotation_angle_deg(Re @ A.T, Rg) for Re, Rg in zip(R_est, R_gt, strict=True)])


def _procrustes(R_est: NDArray[np.float64], R_gt: NDArray[np.float64]) -> NDArray[np.float64]:
    # R_est_i ≈ R_gt_i A  =>  A ≈ R_gt_i^T R_est_i  -> Procrustes over i
    return project_to_so3(np.einsum("nji,njk->ik", R_gt, R_est))


def _align(
    R_est: NDArray[np.float64], R_gt: NDArray[np.float64], robust: bool = False
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    A = _procrustes(R_est, R_gt)
    errs = _errors(R_est, R_gt, A)
    if not robust:
        return A, errs
    for cand in (project_to_so3(Rg.T @ Re) for Re, Rg in zip(R_est, R_gt, strict=True)):
        e = _errors(R_est, R_gt, cand)
        if np.median(e) < np.median(errs):
            A, errs = cand, e
    keep = errs <= np.median(errs)
    refined = _procrustes(R_est[keep], R_gt[keep])
    e = _errors(R_est, R_gt, refined)
    return (refined, e) if np.median(e) < np.median(errs) else (A, errs)


def rotation_errors(
    R_est: NDArray[np.float64], R_gt: NDArray[np.float64], allow_reflection: bool = True, robust: bool = False
) -> RotationAlignment:
    """Align estimated world-to-camera rotations (N, 3, 3) to the truth (N, 3, 3) and return errors; with
    ``robust``, by the least-median alignment (module docstring), which one misplaced view does not turn."""
    R_est = np.asarray(R_est, dtype=np.float64)
    R_gt = np.asarray(R_gt, dtype=np.float64)
    if R_est.shape != R_gt.shape or R_est.ndim != 3 or R_est.shape[1:] != (3, 3) or len(R_est) == 0:
        raise ValueError(f"rotation sets must both be (N, 3, 3), got {R_est.shape} and {R_gt.shape}")
    A, errs = _align(R_est, R_gt, robust)
    result = RotationAlignment(errs, A, False)
    if allow_reflection:
        A2, errs2 = _align(_F @ R_est @ _F, R_gt, robust)
        score = np.median if robust else np.mean
        if score(errs2) < score(errs):
            result = RotationAlignment(errs2, A2, True)
    return result


def silhouette_iou(a: NDArray[np.bool_], b: NDArray[np.bool_]) -> float:
    """Intersection over union of two (H, W) boolean masks; 1.0 when both are empty."""
    a, b = np.asarray(a, bool), np.asarray(b, bool)
    if a.shape != b.shape:
        raise ValueError(f"mask shapes differ: {a.shape} vs {b.shape}")
    union = int(np.logical_or(a, b).sum())
    return 1.0 if union == 0 else float(np.logical_and(a, b).sum() / union)
