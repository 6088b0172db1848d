"""Rigid factorization with missing data (Marques & Costeira), robust to wrong matches.

Model (scaled orthographic, each image's pixel frame): for image f and point p,

    w_fp = M_f @ S_p + t_f,        M_f = s_f * Q_f,  Q_f Q_f^T = I_2

with ``W`` (2F, P) holding u in row 2f and v in row 2f + 1, ``visible`` (F, P) the observed entries.
The solver alternates weighted least squares for each motion block (then projected onto the scaled
Stiefel manifold: ``M_f <- mean(singular values) * U V^T``) and for each point, using only the observed
entries (missing entries are refilled from the model each sweep); several random restarts are run and
the one with the lowest truncated least-squares cost wins. Robustness: after the least-squares fit,
graduated non-convexity (Cauchy-weighted IRLS with a shrinking scale) lowers the pull of wrong matches;
then entries whose residual exceeds ``outlier_sigma`` robust standard deviations are rejected and the
fit is repeated; the rejected entries are reported.

Gauge: S is centred with unit RMS radius; the global rotation is arbitrary, and so is a reflection:
``(M diag(1, 1, -1), diag(1, 1, -1) S)`` explains the data equally well (depth reversal).
:meth:`FactorizationResult.mirrored` gives that twin; the perspective stage chooses between the two.
All arithmetic is float64.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import NDArray

from miner_core.errors import InputError

F64 = NDArray[np.float64]
_J = np.diag([1.0, 1.0, -1.0])
# one fit: motion M (F, 2, 3), translation t (F, 2), structure S (P, 3), residuals (F, P) in pixels
_Fit = tuple[F64, F64, F64, F64]


@dataclass(frozen=True)
class FactorizationResult:
    """Orthographic cameras and structure.

    Attributes:
        motion: (F, 2, 3) scaled-orthographic motion blocks M_f (pixels per world unit).
        translation: (F, 2) image translation t_f in pixels (the projection of the world origin).
        points: (P, 3) structure S (centred, unit RMS radius).
        residuals: (F,) RMS reprojection residual of each image over its inlier entries, in pixels.
        inliers: (F, P) observed entries kept by the robust fit.
        rejected: (F, P) observed entries rejected as outliers.
        filled: (2F, P) the measurement matrix with every entry from the model (missing ones refilled).
        restarts: restarts run; ``best_restart`` the one kept.
    """

    motion: F64
    translation: F64
    points: F64
    residuals: F64
    inliers: NDArray[np.bool_]
    rejected: NDArray[np.bool_]
    filled: F64
    restarts: int
    best_restart: int

    @property
    def scales(self) -> F64:
        """(F,) the scale s_f of each motion block (pixels per world unit)."""
        return np.asarray(np.linalg.norm(self.motion, axis=2).mean(axis=1))

    def rotations(self) -> F64:
        """(F, 3, 3) rotations completed from the motion rows: [m1/|m1|; Gram-Schmidt(m2); r1 x r2]."""
        return np.stack([rotation_from_motion(m) for m in self.motion])

    def mirrored(self) -> FactorizationResult:
        """The depth-reversed twin: motion M J, points J S with J = diag(1, 1, -1); same projections."""
        return replace(self, motion=self.motion @ _J, points=self.points @ _J)

    def mapped(self, A: F64) -> FactorizationResult:
        """The same structure with every image's pixels mapped by the affine ``A`` (3, 3) (e.g. a resize,
        :func:`~miner_core.geometry.frame.pixel_scale_matrix`): motion ``L M_f``, translation ``L t_f + b``,
        residuals scaled by ``sqrt(|det L|)``."""
        L, b = np.asarray(A, dtype=np.float64)[:2, :2], np.asarray(A, dtype=np.float64)[:2, 2]
        motion = np.einsum("ij,fjk->fik", L, self.motion)
        translation = self.translation @ L.T + b
        F, P = len(motion), len(self.points)
        filled = (np.einsum("fij,pj->fpi", motion, self.points) + translation[:, None, :]).transpose(0, 2, 1)
        return replace(self, motion=motion, translation=translation, filled=filled.reshape(2 * F, P),
                       residuals=self.residuals * float(np.sqrt(abs(np.linalg.det(L)))))  # fmt: skip

    def project(self) -> F64:
        """(F, P, 2) model projections of every point in every image."""
        return np.einsum("fij,pj->fpi", self.motion, self.points) + self.translation[:, None, :]


def rotation_from_motion(m: F64) -> F64:
    """(3, 3) rotation from a (2, 3) motion block by Gram-Schmidt on its rows and their cross product
    (paper Eq. 4): rows are the camera's x and y axes in world coordinates, the third its viewing axis."""
    r1 = m[0] / np.linalg.norm(m[0])
    r2 = m[1] - (r1 @ m[1]) * r1
    r2 = r2 / np.linalg.norm(r2)
    return np.stack([r1, r2, np.cross(r1, r2)])


def _stiefel(M: F64) -> F64:
    U, s, Vt = np.linalg.svd(M, full_matrices=False)
    return np.asarray(s.mean() * U @ Vt)


def _validate(W: F64, visible: NDArray[np.bool_], names: list[str] | None) -> tuple[int, int]:
    if W.ndim != 2 or W.shape[0] % 2:
        raise InputError("measurements", f"expected a (2F, P) matrix, got shape {W.shape}")
    F, P = W.shape[0] // 2, W.shape[1]
    if visible.shape != (F, P):
        raise InputError("visibility", f"expected shape {(F, P)}, got {visible.shape}")
    label = names if names is not None else [f"image {f}" for f in range(F)]
    if F < 3:
        raise InputError("measurements", f"rigid factorization needs at least 3 images, got {F}")
    if P < 4:
        raise InputError("measurements", f"rigid factorization needs at least 4 points, got {P}")
    obs = np.repeat(visible, 2, axis=0)
    if not np.all(np.isfinite(W[obs])):
        bad_rows = (~np.isfinite(np.where(obs, W, 0.0))).any(axis=1)
        f = int(np.nonzero(bad_rows)[0][0] // 2)
        raise InputError(label[f], "visible keypoint with a NaN or infinite coordinate")
    for f in range(F):
        if visible[f].sum() < 3:
            raise InputError(label[f], f"only {int(visible[f].sum())} visible keypoints; at least 3 are needed")
    for p in range(P):
        if visible[:, p].sum() < 2:
            raise InputError("measurements", f"point {p} is visible in {int(visible[:, p].sum())} image(s); need 2")
    return F, P


def alternating_fit(
    W: F64, vis: F64, S0: F64, max_iter: int, tol: float, cauchy: float | None = None
) -> tuple[F64, F64, F64, F64]:
    """Alternating weighted least squares from structure S0; returns M (F,2,3), t (F,2), S (P,3), r (F,P).

    With ``cauchy`` = c, the weights are iteratively reweighted each sweep as ``vis / (1 + (r / c)^2)``
    (the Cauchy robust loss); otherwise they are ``vis``.
    """
    F, P = vis.shape
    w = vis.copy()
    Wf = W.reshape(F, 2, P).transpose(0, 2, 1)  # (F, P, 2)
    S = S0.copy()
    prev = np.inf
    M = np.zeros((F, 2, 3))
    t = np.zeros((F, 2))
    for _ in range(max_iter):
        # motion step: weighted LS of [M_f | t_f] from the points, then the scaled Stiefel projection
        A = np.concatenate([S, np.ones((P, 1))], axis=1)  # (P, 4)
        for f in range(F):
            wf = w[f]
            AtA = (A * wf[:, None]).T @ A
            AtB = (A * wf[:, None]).T @ Wf[f]
            X = np.linalg.lstsq(AtA, AtB, rcond=None)[0]  # (4, 2)
            M[f] = _stiefel(X[:3].T)
            t[f] = (wf @ (Wf[f] - S @ M[f].T)) / wf.sum()
        # structure step: weighted LS of every point from the motions
        R = Wf - t[:, None, :]  # (F, P, 2)
        MtM = np.einsum("fp,fia,fib->pab", w, M, M)
        MtR = np.einsum("fp,fia,fpi->pa", w, M, R)
        # a ridge relative to each point's own normal matrix: a point seen by two nearly parallel views
        # (or down-weighted to almost nothing by the robust loss) stays solvable
        ridge = (1e-10 * np.trace(MtM, axis1=1, axis2=2) + 1e-12)[:, None, None] * np.eye(3)
        S = np.linalg.solve(MtM + ridge, MtR[..., None])[..., 0]
        # gauge: centre and unit RMS radius (translation and scale absorb it)
        c = S.mean(0)
        S = S - c
        rms = np.sqrt((S**2).sum(1).mean())
        S = S / rms
        M = M * rms
        t = t + np.einsum("fij,j->fi", M / rms, c)
        res = np.linalg.norm(Wf - np.einsum("fij,pj->fpi", M, S) - t[:, None, :], axis=2)
        if cauchy is not None:
            cost = float((vis * np.log1p((res / cauchy) ** 2)).sum())
            w = vis / (1.0 + (res / cauchy) ** 2)
        else:
            cost = float((w * res**2).sum())
        if prev - cost <= tol * max(prev, 1e-300) or cost < 1e-24:
            break
        prev = cost
    # final motion/translation for the final structure (keeps M, t, S mutually consistent)
    res = np.linalg.norm(Wf - np.einsum("fij,pj->fpi", M, S) - t[:, None, :], axis=2)
    return M, t, S, res


def rigid_factorization(
    W: F64,
    visible: NDArray[np.bool_],
    restarts: int = 8,
    max_iter: int = 2000,
    tol: float = 1e-12,
    robust: bool = True,
    outlier_sigma: float = 3.0,
    min_outlier_px: float = 1.0,
    seed: int = 0,
    names: list[str] | None = None,
) -> FactorizationResult:
    """Factorize keypoint tracks into scaled-orthographic cameras and 3D points (see module docstring).

    Args:
        W: (2F, P) measurements in pixels (u in row 2f, v in row 2f + 1); missing entries may be NaN.
        visible: (F, P) True where the keypoint was observed.
        restarts: random restarts (the first starts from the SVD of the mean-filled matrix).
        max_iter: sweeps per fit.
        tol: relative cost change that stops a fit.
        robust: reject outlying entries and refit.
        outlier_sigma: rejection threshold in robust standard deviations.
        min_outlier_px: never reject residuals below this many pixels.
        seed: seed of the restarts.
        names: image names for error messages.

    Raises:
        InputError: fewer than 3 images or 4 points, an image with fewer than 3 keypoints, a point seen
            in fewer than 2 images, non-finite visible entries, or rank-deficient measurements.
    """
    W = np.asarray(W, dtype=np.float64)
    visible = np.asarray(visible, dtype=bool)
    F, P = _validate(W, visible, names)
    Wz, Vt = _zero_filled_and_svd_basis(W, visible)
    rng = np.random.default_rng(seed)
    best: tuple[float, int, _Fit, NDArray[np.bool_]] | None = None
    sigma0 = 0.0  # robust residual scale, fixed by the first restart so that restarts compare fairly
    for r in range(restarts):
        S0 = Vt[:3].T.copy() if r == 0 else rng.normal(size=(P, 3))
        w = visible.astype(np.float64)
        fit = alternating_fit(Wz, w, S0, max_iter, tol)
        if r == 0:
            sigma0 = max(float(np.median(fit[3][visible])) / 1.1774, 1e-9)  # Rayleigh median -> sigma
        inl = visible.copy()
        if robust:
            # graduated non-convexity: Cauchy IRLS with a shrinking scale, then hard rejection
            fit = _graduated_nonconvexity(Wz, w, visible, fit, max(min_outlier_px, 2.5 * sigma0))
            fit, inl = _reject_outliers(Wz, visible, fit, outlier_sigma, min_outlier_px, max_iter, tol)
        # truncated least squares over every observed entry, with a threshold common to all restarts
        trunc = max(outlier_sigma * 1.7 * sigma0, min_outlier_px)
        score = float(np.minimum(fit[3][visible], trunc).__pow__(2).sum())
        if best is None or score < best[0] - 1e-12:
            best = (score, r, fit, inl)
    assert best is not None
    _, r, fit, inl = best
    return factorization_result(fit, visible, inl, F, P, restarts, r)


def _zero_filled_and_svd_basis(W: F64, visible: NDArray[np.bool_]) -> tuple[F64, F64]:
    """``W`` (2F, P) with missing entries zeroed, and the right singular vectors Vt (min(2F, P), P) of the
    centred row-mean-filled matrix (its first 3 rows seed the first restart).

    Raises:
        InputError: the filled matrix has rank below 3.
    """
    obs2 = np.repeat(visible, 2, axis=0)
    Wz = np.where(obs2, W, 0.0)
    row_mean = (Wz.sum(1) / obs2.sum(1))[:, None]
    Wfill = np.where(obs2, W, row_mean)
    sv = np.linalg.svd(Wfill - Wfill.mean(1, keepdims=True), compute_uv=False)
    if len(sv) < 3 or sv[2] <= 1e-9 * sv[0]:
        raise InputError("measurements", "rank-deficient (the points are collinear or coplanar, or the views agree)")
    _, _, Vt = np.linalg.svd(Wfill - Wfill.mean(1, keepdims=True), full_matrices=False)
    return Wz, Vt


def _graduated_nonconvexity(Wz: F64, w: F64, visible: NDArray[np.bool_], fit: _Fit, c_final: float) -> _Fit:
    """Cauchy-weighted refits from ``fit`` with the scale shrinking geometrically (6 steps) from the 90th
    percentile of the residuals (at least 4 ``c_final``) down to ``c_final`` pixels."""
    M, t, S, res = fit
    for c in np.geomspace(max(float(np.percentile(res[visible], 90)), 4 * c_final), c_final, 6):
        M, t, S, res = alternating_fit(Wz, w, S, 300, 1e-9, cauchy=float(c))
    return M, t, S, res


def _reject_outliers(
    Wz: F64,
    visible: NDArray[np.bool_],
    fit: _Fit,
    outlier_sigma: float,
    min_outlier_px: float,
    max_iter: int,
    tol: float,
) -> tuple[_Fit, NDArray[np.bool_]]:
    """Hard rejection: up to 5 rounds of dropping entries beyond ``outlier_sigma`` robust standard deviations
    (and ``min_outlier_px``) and refitting plain least squares on the rest; returns the fit and inliers (F, P)."""
    M, t, S, res = fit
    inl = visible.copy()
    for _ in range(5):
        sigma = 1.4826 * float(np.median(res[inl]))  # robust scale of inlier residuals
        thr = max(outlier_sigma * sigma, min_outlier_px)
        new = visible & (res <= thr)
        # never reject below the minimum support of a frame (3) or a point (2)
        for f in np.nonzero(new.sum(1) < 3)[0]:
            new[f] = inl[f]
        for p in np.nonzero(new.sum(0) < 2)[0]:
            new[:, p] = inl[:, p]
        changed = not np.array_equal(new, inl)
        inl = new
        M, t, S, res = alternating_fit(Wz, inl.astype(np.float64), S, max_iter, tol)  # plain LS on the inliers
        if not changed:
            break
    return (M, t, S, res), inl


def factorization_result(
    fit: _Fit, visible: NDArray[np.bool_], inl: NDArray[np.bool_], F: int, P: int, restarts: int, best_restart: int
) -> FactorizationResult:
    """The :class:`FactorizationResult` of the winning fit: per-image inlier RMS residuals and the refilled
    (2F, P) matrix.

    Raises:
        InputError: the structure is coplanar (third singular value below 1e-6).
    """
    M, t, S, res = fit
    if np.linalg.svd(S, compute_uv=False)[2] < 1e-6:
        raise InputError("measurements", "rank-deficient structure (the points are coplanar)")
    per_image = np.sqrt((res**2 * inl).sum(1) / np.maximum(inl.sum(1), 1))
    filled = (np.einsum("fij,pj->fpi", M, S) + t[:, None, :]).transpose(0, 2, 1).reshape(2 * F, P)
    return FactorizationResult(
        motion=M,
        translation=t,
        points=S,
        residuals=per_image,
        inliers=inl,
        rejected=visible & ~inl,
        filled=filled,
        restarts=restarts,
        best_restart=best_restart,
    )


def measurement_matrix(points_2d: F64) -> tuple[F64, NDArray[np.bool_]]:
    """(F, P, 2) keypoints with NaN for missing -> ``W`` (2F, P) and ``visible`` (F, P)."""
    pts = np.asarray(points_2d, dtype=np.float64)
    visible = np.all(np.isfinite(pts), axis=2)
    W = pts.transpose(0, 2, 1).reshape(2 * pts.shape[0], pts.shape[1])
    return W, visible
