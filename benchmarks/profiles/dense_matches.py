"""Profile (issue 15 (c)): dense DINOv2 patch matches as the keypoint source on middlebury-dino, measured and
not adopted. See ``dense-matches.md`` beside this file.

Run: ``python benchmarks/profiles/dense_matches.py`` (about 6 minutes on 2 CPU cores).

The method: mutual nearest neighbours of backbone patch descriptors (object-framed grid, stride 7, cells
inside the mask) between every pair of images (the "best buddies" of dino-vit-features), checked against an
affine epipolar geometry (Hartley & Zisserman, Sec. 14.2: ``a u2 + b v2 + c u1 + d v1 + e = 0``; RANSAC over
4-point samples, the Gold Standard distance to the hyperplane in the 4D joint space, the threshold in grid
strides of the photos), chained into tracks as the connected components of the (image, cell) graph
(components with two cells in one image dropped). Then the rigid factorization of the tracks from its own
starts and from a sequential (incremental) start, against the true cameras; and the same visibility pattern
with tracks made exact from the true cameras, to tell the match quality from the solver.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from miner_core.bench.real import triangulate
from miner_core.features.copart import fitting_stride
from miner_core.features.dense import object_features
from miner_core.features.grid import cell_centres
from miner_core.features.point_tracks import chain_tracks
from miner_core.geometry.factorization import (
    alternating_fit,
    measurement_matrix,
    rigid_factorization,
    rotation_from_motion,
)
from miner_core.metrics.cameras import rotation_errors

F64 = NDArray[np.float64]


@dataclass(frozen=True)
class MatchConfig:
    layer: int = -1
    facet: str = "key"
    stride: int = 4
    crop_margin: float = 0.1
    inlier_cells: float = 1.0
    ransac_iters: int = 500
    min_inliers: int = 12
    min_views: int = 3
    max_tracks: int = 300
    seed: int = 0


def mutual_nearest(a: F64, b: F64) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """Mutual nearest neighbours of L2-normalised rows ``a`` (N, C) and ``b`` (M, C) by cosine similarity."""
    sim = a @ b.T
    ab, ba = sim.argmax(1), sim.argmax(0)
    ia = np.nonzero(ba[ab] == np.arange(len(a)))[0]
    return ia, ab[ia]


def affine_epipolar_fit(x1: F64, x2: F64) -> F64:
    """Total least squares hyperplane ``[a, b, c, d, e]`` (unit normal) of the joint points (u2, v2, u1, v1)."""
    X = np.hstack([x2, x1])
    mu = X.mean(0)
    n = np.linalg.svd(X - mu, full_matrices=False)[2][-1]
    return np.asarray(np.append(n, -n @ mu))


def affine_epipolar_ransac(
    x1: F64, x2: F64, threshold: float, iters: int, rng: np.random.Generator
) -> NDArray[np.bool_]:
    """Inliers of the largest 4-point consensus, refitted on its inliers and taken again."""
    n = len(x1)
    if n < 5:
        return np.zeros(n, bool)
    X = np.hstack([x2, x1])
    best = np.zeros(n, bool)
    for _ in range(iters):
        f = affine_epipolar_fit(x1[(s := rng.choice(n, 4, replace=False))], x2[s])
        inl = np.abs(X @ f[:4] + f[4]) <= threshold
        if inl.sum() > best.sum():
            best = inl
    if best.sum() < 4:
        return np.zeros(n, bool)
    f = affine_epipolar_fit(x1[best], x2[best])
    return np.asarray(np.abs(X @ f[:4] + f[4]) <= threshold)


@dataclass(frozen=True)
class PairMatches:
    """The geometric matches of images ``i`` < ``j``: their cells ``ci``, ``cj`` and the affine epipolar
    hyperplane ``f`` = [a, b, c, d, e] refitted on them (``a u_j + b v_j + c u_i + d v_i + e = 0``)."""

    i: int
    j: int
    ci: NDArray[np.int64]
    cj: NDArray[np.int64]
    f: F64


def dense_pairs(
    images: list, backbone: object, masks: list, cfg: MatchConfig
) -> tuple[list[PairMatches], list[F64], int]:
    """Every pair's geometric matches (those with at least ``cfg.min_inliers``), each image's cell centres in
    its photo's pixels, and the cells per image."""
    stride = fitting_stride(cfg.stride, backbone.patch_size, backbone.image_size)  # type: ignore[attr-defined]
    dense = object_features(images, backbone, masks, cfg.layer, cfg.facet, stride, True, cfg.crop_margin,  # type: ignore[arg-type]
                            saliency=False)  # fmt: skip
    Fn, h, w, C = dense.features.shape
    rr, cc = np.divmod(np.arange(h * w), w)
    centre = np.stack([cell_centres(cc, dense.patch, stride), cell_centres(rr, dense.patch, stride)], 1)
    X = dense.features.reshape(Fn, h * w, C).astype(np.float64)
    X /= np.maximum(np.linalg.norm(X, axis=2, keepdims=True), 1e-12)
    iu = np.clip(np.round(centre).astype(int), 0, dense.size - 1)
    fg = [np.nonzero(m[iu[:, 1], iu[:, 0]])[0] for m in dense.masks]
    xy = [dense.to_original(i, centre) for i in range(Fn)]
    rng = np.random.default_rng(cfg.seed)
    pairs = []
    for i in range(Fn):
        for j in range(i + 1, Fn):
            a, b = mutual_nearest(X[i, fg[i]], X[j, fg[j]])
            ci, cj = fg[i][a], fg[j][b]
            thr = cfg.inlier_cells * 0.5 * (dense.cell_side(i) + dense.cell_side(j))
            inl = affine_epipolar_ransac(xy[i][ci], xy[j][cj], thr, cfg.ransac_iters, rng)
            if inl.sum() >= cfg.min_inliers:
                f = affine_epipolar_fit(xy[i][ci[inl]], xy[j][cj[inl]])
                pairs.append(PairMatches(i, j, ci[inl], cj[inl], f))
    return pairs, xy, h * w


def dense_tracks(images: list, backbone: object, masks: list, cfg: MatchConfig) -> F64:
    """(F, P, 2) tracks in each photo's pixels, NaN where unseen."""
    pairs, xy, n_cells = dense_pairs(images, backbone, masks, cfg)
    links = [(p.i, p.j, p.ci, p.cj) for p in pairs]
    tracks = sorted(chain_tracks(n_cells, len(images), links, cfg.min_views), key=len, reverse=True)[: cfg.max_tracks]
    pts = np.full((len(images), len(tracks), 2), np.nan)
    for p, t in enumerate(tracks):
        for img, cell in t:
            pts[img, p] = xy[img][cell]
    return pts


def epipolar_direction_errors(pairs: list[PairMatches], cams: list) -> F64:
    """(N, 2) per pair and image: the angle between the two views' viewing axes (deg), and the error
    (deg, lines unsigned) of the fitted epipolar lines' direction against the true one. Under (near)
    orthographic cameras the epipolar lines of image i run along the projection of view j's viewing axis,
    ``(R_i R_j^T e_3)_xy`` (Shapiro, Zisserman & Brady 1995); the fit's lines in image i have the normal
    (c, d), in image j (a, b)."""
    rows = []
    for p in pairs:
        Ri, Rj = cams[p.i].R, cams[p.j].R
        baseline = float(np.degrees(np.arccos(np.clip(Ri[2] @ Rj[2], -1.0, 1.0))))
        for normal, true in ((p.f[2:4], (Ri @ Rj[2])[:2]), (p.f[0:2], (Rj @ Ri[2])[:2])):
            line = np.array([-normal[1], normal[0]]) / np.linalg.norm(normal)
            cos = abs(line @ true) / max(float(np.linalg.norm(true)), 1e-12)
            rows.append((baseline, float(np.degrees(np.arccos(np.clip(cos, 0.0, 1.0))))))
    return np.asarray(rows)


def _triangulate(Wf: F64, M: F64, t: F64, views: NDArray[np.int64], vis: NDArray[np.bool_]) -> F64:
    """(n, 3) least-squares points from the scaled-orthographic cameras ``M`` (F, 2, 3), ``t`` (F, 2) of
    ``views``: point k from its observations ``Wf[f, k]`` ((F, n, 2) pixels) where ``vis[f, k]``."""
    w = vis[views].astype(np.float64)  # (V, n)
    Mv, R = M[views], Wf[views] - t[views][:, None, :]
    A = np.einsum("vk,via,vib->kab", w, Mv, Mv) + 1e-9 * np.eye(3)
    b = np.einsum("vk,via,vki->ka", w, Mv, R)
    return np.asarray(np.linalg.solve(A, b[..., None])[..., 0])


def sequential_start(Wz: F64, visible: NDArray[np.bool_], sweeps: int = 100) -> F64 | None:
    """A start (P, 3) for sparse tracks, where the alternation from the SVD or from random structures stops
    in a poor minimum (tracks seen in 3-4 of 24 views: 8 px RMS on noise-free data). Incremental, as in
    sequential structure from motion: the three views sharing the most points are fitted on those points
    (complete data); then, repeatedly, the points seen by two or more placed views are triangulated, the
    unplaced view seeing the most reconstructed points (at least 4) is added and the placed views and
    reconstructed points are refitted (``sweeps`` alternations from the current structure). Points never
    reconstructed start at the origin. None when no three views share 4 points."""
    F, P = visible.shape
    Wf = Wz.reshape(F, 2, P).transpose(0, 2, 1)
    common = visible.astype(np.int64) @ visible.T.astype(np.int64)  # (F, F) shared points
    best, seed = 3, None
    for a in range(F):
        for b in range(a + 1, F):
            if common[a, b] <= best:
                continue
            shared = visible[a] & visible[b]
            c_counts = (visible[:, shared]).sum(1)
            c_counts[[a, b]] = -1
            c = int(np.argmax(c_counts))
            if c_counts[c] > best:
                best, seed = int(c_counts[c]), (a, b, c)
    if seed is None:
        return None
    placed = np.array(sorted(seed))
    known = visible[placed].all(0)
    S = np.zeros((P, 3))
    M, t = np.zeros((F, 2, 3)), np.zeros((F, 2))
    first = True
    while True:
        pts = np.nonzero(known)[0]
        Wsub = Wz.reshape(F, 2, P)[placed].reshape(-1, P)[:, pts]
        # the seed's points are seen in all three views: the SVD of the complete submatrix starts it
        S0 = np.linalg.svd(Wsub - Wsub.mean(1, keepdims=True), full_matrices=False)[2][:3].T if first else S[pts]
        first = False
        Msub, tsub, Ssub, _ = alternating_fit(Wsub, visible[np.ix_(placed, pts)].astype(np.float64), S0, sweeps, 1e-9)
        M[placed], t[placed], S[pts] = Msub, tsub, Ssub
        seen_twice = visible[placed].sum(0) >= 2
        new = seen_twice & ~known
        if new.any():
            S[new] = _triangulate(Wf[:, new], M, t, placed, visible[:, new])
            known |= new
        rest = np.setdiff1d(np.arange(F), placed)
        if len(rest) == 0:
            break
        support = visible[rest][:, known].sum(1)
        if support.max() < 4:
            break
        placed = np.sort(np.append(placed, rest[int(np.argmax(support))]))
    return S


def factorize(points: F64, cams: list, sequential: bool) -> tuple[float, float]:
    """Median rotation error (deg, reflection allowed) and median per-view RMS residual (px)."""
    keep = np.isfinite(points).all(2).sum(1) >= 3
    W, v = measurement_matrix(points[keep])
    truth = np.stack([c.R for c, k in zip(cams, keep, strict=True) if k])
    if not sequential:
        f = rigid_factorization(W, v, seed=0)
        return rotation_errors(f.rotations(), truth).median_deg, float(np.median(f.residuals))
    Wz = np.where(np.repeat(v, 2, 0), W, 0.0)
    S0 = sequential_start(Wz, v)
    assert S0 is not None
    M, _, _, res = alternating_fit(Wz, v.astype(np.float64), S0, 2000, 1e-12)
    ok = np.linalg.norm(M, axis=(1, 2)) > 1e-9  # a view the start never reached and the fit left at zero
    R = np.stack([rotation_from_motion(m) for m in M[ok]])
    rms = np.sqrt((res**2 * v).sum(1) / v.sum(1))[ok]
    return rotation_errors(R, truth[ok]).median_deg, float(np.median(rms))


def exact_tracks(points: F64, cams: list, noise: float) -> F64:
    """The visibility pattern of ``points`` with each track triangulated from the true cameras and
    reprojected, plus Gaussian noise of ``noise`` pixels."""
    out = np.full_like(points, np.nan)
    for k in range(points.shape[1]):
        seen = np.nonzero(np.isfinite(points[:, k]).all(1))[0]
        X = triangulate(points[seen, k], [cams[f] for f in seen])
        for f in seen:
            out[f, k] = cams[f].project(X[None]).uv[0]
    return out + np.random.default_rng(0).normal(0, noise, out.shape)


def main() -> None:
    from miner_core.bench.real import dino_set, load_cameras, track_residuals
    from miner_core.features.backbones import resolve_backbone
    from miner_core.io.images import read_mask, read_rgb
    from miner_core.settings import get_settings

    st, d = get_settings(), dino_set()
    stems, cams = load_cameras(d / "cameras.json", d / "images")
    masks = [read_mask(d / "masks" / f"{s}.png") for s in stems]
    imgs = [read_rgb(d / "images" / f"{s}.png") for s in stems]
    rb = resolve_backbone("dinov2_vits14_focus", None, st.weights_dir, "cpu", strict=False)
    print("| tracks from | tracks | views per track | residual under the true cameras, median / p75 (px) |"
          " factorization, own starts | own + sequential start |")  # fmt: skip
    print("| --- | --- | --- | --- | --- | --- |")
    first = None
    for kw in ({}, {"inlier_cells": 0.5}, {"layer": 9}, {"layer": 9, "facet": "token", "inlier_cells": 0.5}):
        pts = dense_tracks(imgs, rb.backbone, masks, MatchConfig(**kw))
        first = pts if first is None else first
        med = [r["median_px"] for r in track_residuals(pts, cams)]
        own, seq = factorize(pts, cams, False), factorize(pts, cams, True)
        print(f"| matches {kw or 'defaults'} | {pts.shape[1]} | {np.isfinite(pts).all(2).sum(0).mean():.2f} | "
              f"{np.median(med):.1f} / {np.percentile(med, 75):.1f} | {own[0]:.1f} deg ({own[1]:.1f} px) | "
              f"{seq[0]:.1f} deg ({seq[1]:.1f} px) |", flush=True)  # fmt: skip
    assert first is not None
    pairs, _, _ = dense_pairs(imgs, rb.backbone, masks, MatchConfig())
    err = epipolar_direction_errors(pairs, cams)
    print("\n| views apart (deg) | pairs | epipolar direction error, median / p25 / p75 (deg) | share under 10 deg |")
    print("| --- | --- | --- | --- |")
    for lo, hi in ((0, 30), (30, 60), (60, 90), (90, 180)):
        e = err[(err[:, 0] >= lo) & (err[:, 0] < hi), 1]
        print(f"| {lo}-{hi} | {len(e) // 2} | {np.median(e):.1f} / {np.percentile(e, 25):.1f} / "
              f"{np.percentile(e, 75):.1f} | {np.mean(e < 10):.2f} |", flush=True)
    print("(random line directions: median 45, share under 10 deg 0.11)\n")
    for noise in (0.0, 2.0, 5.0):
        p = exact_tracks(first, cams, noise)
        own, seq = factorize(p, cams, False), factorize(p, cams, True)
        print(f"| exact tracks, the defaults' pattern, {noise} px noise | {p.shape[1]} | | | "
              f"{own[0]:.1f} deg ({own[1]:.1f} px) | {seq[0]:.1f} deg ({seq[1]:.1f} px) |", flush=True)


if __name__ == "__main__":
    main()
