"""Incremental scaled-orthographic structure from motion for sparse point tracks.

Beyond the paper. Point tracks matched between pairs of photographs (:mod:`miner_core.features.point_tracks`)
are seen in a few views each (about 4 of 24 on middlebury-dino), and the global missing-data alternation of
:func:`~miner_core.geometry.factorization.rigid_factorization` stops in poor minima on that pattern: even
exact tracks of the dino's pattern (triangulated from the true cameras and reprojected, 0.8 px from the
scaled-orthographic model under the true rotations) came out 40-50 deg off. This solver grows the
reconstruction one view at a time, as sequential structure from motion does:

1. **Seed:** the three views sharing the most tracks; their complete sub-matrix is factorized
   (:func:`~miner_core.geometry.factorization.alternating_fit` from its SVD basis, the Tomasi-Kanade model).
2. **Grow:** the unplaced view seeing the most reconstructed points is resected (affine least squares,
   projected onto the scaled Stiefel manifold), provided it sees at least ``min_support`` of them; the
   points now seen by two placed views are triangulated; a Levenberg-Marquardt bundle adjustment (soft-L1,
   ``loss_scale_px``) refines every placed view and point. A view registered by a handful of points is
   the usual failure (a near-planar patch has two resections), so views below ``min_support`` stay out.
3. **Finish:** a longer bundle adjustment; observations whose residual exceeds ``outlier_px`` are rejected
   and the adjustment runs once more without them.

Model, as in :mod:`miner_core.geometry.factorization`: ``w_fp = s_f Q_f S_p + t_f`` (pixels), Q_f the first two
rows of the rotation R_f (world-to-camera, OpenCV axes), parametrised by its rotation vector and log scale.
Limit, measured on a synthetic 16-view ring (``tests/geometry/test_incremental.py``): exact tracks come out
within 0.1 deg, but 2 % of gross wrong matches (20-40 px) that survive into the seed bend its three-view
structure, and the cameras end 4.4 deg off (median); at 5 %, the seed alone is 7.7 deg off. The pairs'
fundamental-matrix RANSAC (:mod:`miner_core.features.point_tracks`) keeps such matches rare on photographs.

The result is a :class:`~miner_core.geometry.factorization.FactorizationResult` over the placed views and the
points they reconstruct, in its gauge (points centred, unit RMS radius), so the perspective stages take it
unchanged.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import least_squares
from scipy.sparse import lil_matrix
from scipy.spatial.transform import Rotation

from miner_core.errors import InputError
from miner_core.geometry.factorization import F64, FactorizationResult, alternating_fit, factorization_result

I64 = NDArray[np.int64]


@dataclass(frozen=True)
class IncrementalResult:
    """Result of :func:`incremental_factorization`.

    Attributes:
        views: (V,) indices of the placed views, ascending.
        points: (Q,) indices of the tracks reconstructed (seen by two or more placed views), ascending.
        factorization: the cameras and structure over ``views`` x ``points``.
        support: (F,) for every view, the reconstructed points it sees when the growth stopped (placed
            views: all their points).
        order: the views in the order they were placed (the seed's three first).
    """

    views: I64
    points: I64
    factorization: FactorizationResult
    support: I64
    order: list[int]


def _bundle_adjust(
    obs_view: I64, obs_point: I64, obs: F64, rotvec: F64, logscale: F64, t: F64, X: F64,
    views: I64, points: I64, loss_scale_px: float, max_nfev: int,
) -> F64:  # fmt: skip
    """Refine ``rotvec`` (F, 3), ``logscale`` (F,), ``t`` (F, 2) of ``views`` and ``X`` (P, 3) of ``points`` in
    place on the observations ``obs`` (n, 2) of (``obs_view``, ``obs_point``) among them; returns each used
    observation's residual norm (pixels), in the order of the observations kept."""
    vpos = np.full(len(rotvec), -1)
    vpos[views] = np.arange(len(views))
    ppos = np.full(len(X), -1)
    ppos[points] = np.arange(len(points))
    use = (vpos[obs_view] >= 0) & (ppos[obs_point] >= 0)
    of, op, ob = vpos[obs_view[use]], ppos[obs_point[use]], obs[use]
    V, P = len(views), len(points)
    x0 = np.concatenate([rotvec[views].ravel(), logscale[views], t[views].ravel(), X[points].ravel()])

    def unpack(x: F64) -> tuple[F64, F64, F64, F64]:
        return x[: 3 * V].reshape(V, 3), x[3 * V : 4 * V], x[4 * V : 6 * V].reshape(V, 2), x[6 * V :].reshape(P, 3)

    def fun(x: F64) -> F64:
        r, ls, tt, XX = unpack(x)
        Q = Rotation.from_rotvec(r).as_matrix()[:, :2, :]
        uv = np.exp(ls)[of, None] * np.einsum("nij,nj->ni", Q[of], XX[op]) + tt[of]
        # gauge: the scale is shared between s_f and X; the views' mean log scale stays where it started
        return np.asarray(np.append((uv - ob).ravel(), 100.0 * (ls.mean() - ls0)))

    ls0 = float(logscale[views].mean())
    n = len(of)
    sparsity = lil_matrix((2 * n + 1, len(x0)), dtype=np.int8)
    sparsity[2 * n, 3 * V : 4 * V] = 1
    rows = np.arange(2 * n)
    o = rows // 2
    sparsity[rows[:, None], 3 * of[o][:, None] + np.arange(3)] = 1
    sparsity[rows, 3 * V + of[o]] = 1
    sparsity[rows[:, None], 4 * V + 2 * of[o][:, None] + np.arange(2)] = 1
    sparsity[rows[:, None], 6 * V + 3 * op[o][:, None] + np.arange(3)] = 1
    sol = least_squares(fun, x0, jac_sparsity=sparsity, loss="soft_l1", f_scale=loss_scale_px,
                        max_nfev=max_nfev, x_scale="jac")  # fmt: skip
    r, ls, tt, XX = unpack(sol.x)
    rotvec[views], logscale[views], t[views], X[points] = r, ls, tt, XX
    return np.asarray(np.linalg.norm(fun(sol.x)[:-1].reshape(-1, 2), axis=1))


def _motion(rotvec: F64, logscale: F64) -> F64:
    """(F, 2, 3) motion blocks s_f Q_f."""
    return np.asarray(np.exp(logscale)[:, None, None] * Rotation.from_rotvec(rotvec).as_matrix()[:, :2, :])


def _triangulate(W: F64, M: F64, t: F64, vis: NDArray[np.bool_]) -> F64:
    """(n, 3) least-squares points from observations ``W`` (F, n, 2) where ``vis`` (F, n), cameras ``M``
    (F, 2, 3), ``t`` (F, 2) (rows of views that do not see a point carry no weight)."""
    w = vis.astype(np.float64)
    A = np.einsum("fk,fia,fib->kab", w, M, M) + 1e-9 * np.eye(3)
    b = np.einsum("fk,fia,fki->ka", w, M, np.nan_to_num(W) - t[:, None, :])
    return np.asarray(np.linalg.solve(A, b[..., None])[..., 0])


def resect_scaled_orthographic(X: F64, uv: F64, trim_px: float = 3.0) -> tuple[F64, float, F64]:
    """The scaled-orthographic camera that maps points ``X`` (n, 3), n >= 4, to pixels ``uv`` (n, 2): the
    affine least-squares camera, refitted three times on the points within ``max(trim_px, 3 x median)``
    pixels of it (wrong matches), projected onto the scaled Stiefel manifold. Returns its rotation vector
    (3,), log scale and translation (2,)."""
    A = np.c_[X, np.ones(len(X))]
    use = np.ones(len(X), dtype=bool)
    for _ in range(4):
        sol = np.linalg.lstsq(A[use], uv[use], rcond=None)[0]  # (4, 2)
        r = np.linalg.norm(A @ sol - uv, axis=1)
        nxt = r <= max(trim_px, 3.0 * float(np.median(r)))
        if nxt.sum() < 4 or (nxt == use).all():
            break
        use = nxt
    U, s, Vt = np.linalg.svd(sol[:3].T, full_matrices=False)
    Q = U @ Vt
    R = np.vstack([Q, np.cross(Q[0], Q[1])])
    return Rotation.from_matrix(R).as_rotvec(), float(np.log(s.mean())), sol[3]


def _seed(visible: NDArray[np.bool_], min_shared: int) -> tuple[int, int, int]:
    """The three views sharing the most points (at least ``min_shared``)."""
    F = len(visible)
    best, seed = min_shared - 1, None
    v = visible.astype(np.int64)
    for a in range(F):
        for b in range(a + 1, F):
            shared = visible[a] & visible[b]
            counts = v[:, shared].sum(1)
            counts[[a, b]] = -1
            c = int(np.argmax(counts))
            if counts[c] > best:
                best, seed = int(counts[c]), (a, b, c)
    if seed is None:
        raise InputError("point tracks", f"no three views share {min_shared} tracks")
    return seed


def incremental_factorization(
    points_2d: F64,
    min_support: int = 16,
    loss_scale_px: float = 2.0,
    outlier_px: float = 6.0,
    grow_nfev: int = 50,
    final_nfev: int = 200,
) -> IncrementalResult:
    """Place views one at a time from point tracks (see the module docstring).

    Args:
        points_2d: (F, P, 2) tracks in each view's pixels, NaN where unseen.
        min_support: reconstructed points a view must see to be placed (and tracks the seed's three views
            must share). Chosen on middlebury-dino's SIFT tracks: 10-12 placed one wrong view (94 deg),
            16 and 20 placed 11 and 10 views within 7.2 and 2.6 deg (this code with 16: 11 within 7.7).
        loss_scale_px: soft-L1 scale of the bundle adjustments (pixels).
        outlier_px: observations with a larger final residual are rejected before the last adjustment.
        grow_nfev, final_nfev: function evaluations per adjustment while growing, and at the end.

    Raises:
        InputError: no three views share ``min_support`` tracks.
    """
    pts = np.asarray(points_2d, dtype=np.float64)
    F, P = pts.shape[:2]
    visible: NDArray[np.bool_] = np.asarray(np.isfinite(pts).all(2), dtype=bool)
    ov, op = np.nonzero(visible)
    obs = pts[ov, op]
    order = list(_seed(visible, min_support))
    rotvec, logscale, t, X, known = _seed_fit(pts, visible, order)
    support = np.zeros(F, dtype=np.int64)
    while True:
        placed = np.array(sorted(order))
        new = (visible[placed].sum(0) >= 2) & ~known
        if new.any():
            X[new] = _triangulate(pts[placed][:, new], _motion(rotvec[placed], logscale[placed]), t[placed],
                                  visible[placed][:, new])  # fmt: skip
            known |= new
        _bundle_adjust(ov, op, obs, rotvec, logscale, t, X, placed, np.nonzero(known)[0], loss_scale_px, grow_nfev)
        support = (visible & known).sum(1)
        rest = [f for f in range(F) if f not in order]
        if not rest or support[rest].max() < min_support:
            break
        f = rest[int(np.argmax(support[rest]))]
        m = visible[f] & known
        rotvec[f], logscale[f], t[f] = resect_scaled_orthographic(X[m], pts[f, m])
        order.append(f)
    views, kept = np.array(sorted(order)), np.nonzero(known)[0]
    res = _bundle_adjust(ov, op, obs, rotvec, logscale, t, X, views, kept, loss_scale_px, final_nfev)
    used = np.isin(ov, views) & known[op]
    good = np.ones(len(ov), dtype=bool)
    good[np.nonzero(used)[0][res > outlier_px]] = False
    if not good.all():
        _bundle_adjust(ov[good], op[good], obs[good], rotvec, logscale, t, X, views, kept, loss_scale_px, final_nfev)
    inl = np.zeros((F, P), dtype=bool)
    inl[ov[good], op[good]] = True
    fact = _in_gauge(pts, visible, inl, _motion(rotvec[views], logscale[views]), t[views], X[kept], views, kept)
    return IncrementalResult(views, kept, fact, support, order)


def _seed_fit(
    pts: F64, visible: NDArray[np.bool_], seed: list[int]
) -> tuple[F64, F64, F64, F64, NDArray[np.bool_]]:
    """Factorize the ``seed`` views' complete tracks (trimmed: residuals above max(3 px, 3 x median) out,
    refitted up to three times). Returns every view's rotation vector (F, 3), log scale (F,) and translation
    (F, 2) (zero outside the seed), the points (P, 3) and which of them the seed reconstructed (P,)."""
    F, P = visible.shape
    cols = np.nonzero(visible[seed].all(0))[0]
    Wall = pts[seed].transpose(0, 2, 1).reshape(6, P)  # the seed's complete columns are cols
    for trim in range(4):  # the last fit is always on the columns kept
        Wsub = Wall[:, cols]
        S0 = np.linalg.svd(Wsub - Wsub.mean(1, keepdims=True), full_matrices=False)[2][:3].T
        M, t3, S, res3 = alternating_fit(Wsub, np.ones((3, len(cols))), S0, 500, 1e-12)
        r = res3.max(0)
        keep = r <= max(3.0, 3.0 * float(np.median(r)))
        if trim == 3 or keep.sum() < 4 or keep.all():
            break
        cols = cols[keep]
    known = np.zeros(P, dtype=bool)
    known[cols] = True
    rotvec, logscale, t, X = np.zeros((F, 3)), np.zeros(F), np.zeros((F, 2)), np.zeros((P, 3))
    for k, f in enumerate(seed):
        Q = M[k] / np.linalg.norm(M[k], axis=1, keepdims=True)
        U, _, Vt = np.linalg.svd(np.vstack([Q, np.cross(Q[0], Q[1])]))  # nearest rotation (rounding)
        rotvec[f] = Rotation.from_matrix(U @ Vt).as_rotvec()
        logscale[f], t[f] = np.log(np.linalg.norm(M[k], axis=1).mean()), t3[k]
    X[known] = S
    return rotvec, logscale, t, X, known


def _in_gauge(
    pts: F64, visible: NDArray[np.bool_], inliers: NDArray[np.bool_], Mv: F64, tv: F64, Sk: F64, views: I64,
    kept: I64,
) -> FactorizationResult:  # fmt: skip
    """The :class:`FactorizationResult` of motion ``Mv`` (V, 2, 3), translation ``tv`` (V, 2) and points ``Sk``
    (Q, 3) of ``views`` x ``kept`` in the factorization's gauge (points centred with unit RMS radius)."""
    mu = Sk.mean(0)
    scale = float(np.sqrt(((Sk - mu) ** 2).sum(1).mean()))
    tv = tv + np.einsum("fij,j->fi", Mv, mu)
    Mv, Sk = Mv * scale, (Sk - mu) / scale
    vis = visible[np.ix_(views, kept)]
    inl = inliers[np.ix_(views, kept)] & vis
    fitted = np.einsum("fij,pj->fpi", Mv, Sk) + tv[:, None, :]
    resid = np.where(vis, np.linalg.norm(np.nan_to_num(pts[np.ix_(views, kept)]) - fitted, axis=2), 0.0)
    return factorization_result((Mv, tv, Sk, resid), vis, inl, len(views), len(kept), 1, 0)
