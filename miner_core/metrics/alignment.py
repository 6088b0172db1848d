"""Similarity alignment of point sets by Coherent Point Drift (Myronenko & Song, TPAMI 2010).

The paper aligns reconstructions to the ground truth with CPD optimising rotation, translation and
uniform scale. CPD is local, so :func:`align_multistart` starts it from the 24 rotations of the cube and
keeps the result with the lowest Chamfer distance. Float64 throughout.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.distance import cdist

from miner_core.metrics.pointcloud import nearest_distances


@dataclass(frozen=True)
class SimilarityTransform:
    """``y -> s * R @ y + t``: scale ``s``, rotation ``R`` (3, 3, det +1), translation ``t`` (3,)."""

    s: float
    R: NDArray[np.float64]
    t: NDArray[np.float64]

    def apply(self, points: NDArray[np.float64]) -> NDArray[np.float64]:
        """Transform (N, 3) points."""
        return np.asarray(self.s * points @ self.R.T + self.t)

    @staticmethod
    def identity() -> SimilarityTransform:
        return SimilarityTransform(1.0, np.eye(3), np.zeros(3))


@dataclass(frozen=True)
class CPDResult:
    """Result of :func:`cpd_similarity`: the transform, final sigma^2 and iterations run."""

    transform: SimilarityTransform
    sigma2: float
    iterations: int


def cpd_similarity(
    target: NDArray[np.float64],
    source: NDArray[np.float64],
    w: float = 0.0,
    max_iter: int = 100,
    tol: float = 1e-7,
) -> CPDResult:
    """Rigid CPD with uniform scale: find (s, R, t) moving ``source`` (M, D) onto ``target`` (N, D).

    Args:
        target: the fixed points X (N, D).
        source: the moving points Y (M, D).
        w: weight of the uniform outlier component, in [0, 1).
        max_iter: EM iterations at most.
        tol: stop when sigma^2 changes by less than ``tol`` (relative).
    """
    X = np.asarray(target, dtype=np.float64)
    Y = np.asarray(source, dtype=np.float64)
    N, D = X.shape
    M = len(Y)
    s, R, t = 1.0, np.eye(D), np.zeros(D)
    TY = Y.copy()
    sigma2 = float(cdist(X, Y, "sqeuclidean").sum() / (D * N * M))
    iterations = 0
    for _ in range(max_iter):
        iterations += 1
        d2 = cdist(X, TY, "sqeuclidean")  # (N, M)
        P = np.exp(-d2 / (2.0 * sigma2))
        c = (2.0 * np.pi * sigma2) ** (D / 2.0) * w / (1.0 - w) * M / N if w > 0 else 0.0
        den = P.sum(axis=1, keepdims=True) + c
        P = P / np.maximum(den, 1e-300)
        pn, pm = P.sum(axis=1), P.sum(axis=0)
        Np = float(pn.sum())
        if Np < 1e-12:
            break
        mu_x = pn @ X / Np
        mu_y = pm @ Y / Np
        Xh, Yh = X - mu_x, Y - mu_y
        A = Xh.T @ P @ Yh
        U, _, Vt = np.linalg.svd(A)
        C = np.eye(D)
        C[-1, -1] = np.linalg.det(U @ Vt)
        R = U @ C @ Vt
        trAR = float(np.trace(A.T @ R))
        s = trAR / float(pm @ (Yh**2).sum(axis=1))
        t = mu_x - s * R @ mu_y
        new_sigma2 = max((float(pn @ (Xh**2).sum(axis=1)) - s * trAR) / (Np * D), 1e-12)
        TY = s * Y @ R.T + t
        done = abs(new_sigma2 - sigma2) <= tol * sigma2
        sigma2 = new_sigma2
        if done:
            break
    return CPDResult(SimilarityTransform(s, R, t), sigma2, iterations)


def cube_rotations() -> list[NDArray[np.float64]]:
    """The 24 proper rotations of the cube (signed permutation matrices with det +1)."""
    out = []
    for perm in itertools.permutations(range(3)):
        for signs in itertools.product((1.0, -1.0), repeat=3):
            R = np.zeros((3, 3))
            for i, j in enumerate(perm):
                R[i, j] = signs[i]
            if np.linalg.det(R) > 0:
                out.append(R)
    return out


@dataclass(frozen=True)
class AlignmentResult:
    """Best similarity found by :func:`align_multistart` and the symmetric mean NN distance it reached."""

    transform: SimilarityTransform
    chamfer: float
    start_index: int


def _chamfer(a: NDArray[np.float64], b: NDArray[np.float64]) -> float:
    return float((nearest_distances(a, b).mean() + nearest_distances(b, a).mean()) / 2.0)


def align_multistart(
    target: NDArray[np.float64],
    source: NDArray[np.float64],
    seed: int = 0,
    n_coarse: int = 300,
    n_fine: int = 600,
    keep: int = 2,
) -> AlignmentResult:
    """Align ``source`` (M, 3) to ``target`` (N, 3) by CPD from the 24 cube rotations.

    Each start rotates the centred source, runs a short CPD on ``n_coarse`` points; the ``keep`` best
    starts (by Chamfer distance) are refined on ``n_fine`` points, and the lowest Chamfer wins.
    """
    rng = np.random.default_rng(seed)

    def sub(a: NDArray[np.float64], n: int) -> NDArray[np.float64]:
        return a if len(a) <= n else a[rng.choice(len(a), n, replace=False)]

    X = np.asarray(target, np.float64)
    Y = np.asarray(source, np.float64)
    cy, cx = Y.mean(0), X.mean(0)
    scale0 = np.sqrt(((X - cx) ** 2).sum(1).mean() / max(((Y - cy) ** 2).sum(1).mean(), 1e-18))
    Xc, Yc = sub(X, n_coarse), sub(Y, n_coarse)
    Xf, Yf = sub(X, n_fine), sub(Y, n_fine)

    def compose(Q: NDArray[np.float64], res: SimilarityTransform) -> SimilarityTransform:
        # start: y -> scale0 * Q (y - cy) + cx ; then res
        s = res.s * scale0
        R = res.R @ Q
        t = res.s * res.R @ (cx - scale0 * Q @ cy) + res.t
        return SimilarityTransform(s, R, t)

    coarse = []
    for k, Q in enumerate(cube_rotations()):
        start = SimilarityTransform(scale0, Q, cx - scale0 * Q @ cy)
        res = cpd_similarity(Xc, start.apply(Yc), max_iter=40, tol=1e-5)
        T = compose(Q, res.transform)
        coarse.append((_chamfer(Xc, T.apply(Yc)), k, T))
    coarse.sort(key=lambda x: x[0])
    best: AlignmentResult | None = None
    for _, k, T in coarse[:keep]:
        res = cpd_similarity(Xf, T.apply(Yf), max_iter=100, tol=1e-8)
        r = res.transform
        final = SimilarityTransform(r.s * T.s, r.R @ T.R, r.s * r.R @ T.t + r.t)
        cd = _chamfer(Xf, final.apply(Yf))
        if best is None or cd < best.chamfer:
            best = AlignmentResult(final, cd, k)
    assert best is not None
    return best
