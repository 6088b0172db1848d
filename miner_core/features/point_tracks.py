"""Point tracks between photographs of one object: SIFT matches verified by epipolar geometry, chained.

Beyond the paper, for clusters that show one physical object (a folder of photographs a user hands in). The
co-part keypoints match *regions* across instances; on one object's photographs they, and dense DINOv2
patch matches, leave the cameras unrecoverable on middlebury-dino (46.5 px track residual under the true
cameras; pairwise epipolar directions near random: ``benchmarks/profiles/dense-matches.md``). Local
features find the same *point*: on the dino's 24 photos SIFT tracks sit 0.64 px (median) from the
triangulation under the true cameras.

Method: SIFT (OpenCV; Lowe 2004) detected inside each mask (dilated by 2 pixels) on the image scaled
down or up (by at most ``max_upscale``: more only costs time on small renders, 11 s instead of 25 s to match
the demo's 101 at 96 px) so that its longer side is ``detect_side`` pixels (the dino's 320 x 240 photos give
200-500 keypoints each at 640; scaled to 3200 x 2400 they cost the same, 0.09 s per image, where detecting at
that size took 7.2 s and a 1 px tolerance there kept 27 of a pair's 94 verified matches); for every pair
of images (or the ``pairs`` asked for), nearest neighbours that pass Lowe's ratio test, then a fundamental
matrix by RANSAC (``ransac_px`` in the detection frames: 2 px there is the 1 px of the dino's photos that
the defaults were chosen with); a pair with fewer than ``min_pair_inliers`` inliers contributes nothing.
Tracks are the connected components of the (image, keypoint) match graph; a component with two keypoints
of one image (a wrong match somewhere) is dropped, as are tracks seen in fewer than ``min_views`` images.
Frames: each image's pixels, pixel centres at integers (OpenCV's keypoint coordinates).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from miner_core.errors import InputError

F64 = NDArray[np.float64]
I64 = NDArray[np.int64]


@dataclass(frozen=True)
class PointTrackConfig:
    """Settings of :func:`point_tracks` (defaults chosen on middlebury-dino, the only real set here)."""

    detect_side: int = 640
    max_upscale: float = 2.0
    contrast_threshold: float = 0.01
    ratio: float = 0.8
    ransac_px: float = 2.0
    min_pair_inliers: int = 12
    min_views: int = 3


@dataclass(frozen=True)
class PointTracks:
    """Tracks of :func:`point_tracks`.

    Attributes:
        points: (F, P, 2) each track's pixel in each image, NaN where unseen.
        keypoints: (F,) SIFT keypoints detected per image.
        pairs: (i, j, inliers) for every pair that passed verification.
    """

    points: F64
    keypoints: I64
    pairs: list[tuple[int, int, int]]


def chain_tracks(
    n_nodes: int, n_images: int, links: Sequence[tuple[int, int, I64, I64]], min_views: int
) -> list[I64]:
    """Connected components of a match graph whose nodes are (image, index < ``n_nodes``): ``links`` are
    (image i, image j, indices in i, indices in j). Components holding one node per image and at least
    ``min_views`` nodes are returned as (k, 2) [image, index] arrays."""
    if not links:
        return []
    r = np.concatenate([i * n_nodes + a for i, _, a, _ in links])
    c = np.concatenate([j * n_nodes + b for _, j, _, b in links])
    nodes = n_images * n_nodes
    _, label = connected_components(coo_matrix((np.ones(len(r)), (r, c)), shape=(nodes, nodes)), directed=False)
    used = np.unique(np.concatenate([r, c]))
    used = used[np.argsort(label[used], kind="stable")]
    tracks = []
    for comp in np.split(used, np.nonzero(np.diff(label[used]))[0] + 1):
        img = comp // n_nodes
        if len(np.unique(img)) == len(img) and len(img) >= min_views:
            tracks.append(np.stack([img, comp % n_nodes], axis=1))
    return tracks


Features = tuple[F64, NDArray[np.float32] | None, F64]
"""One image's keypoints (n, 2) in its pixels, descriptors (n, 128) and keypoints (n, 2) in the detection
frame (the image scaled as :func:`_detect` says)."""


def _detect(image: NDArray[np.uint8], mask: NDArray[np.bool_], cfg: PointTrackConfig) -> Features:
    """SIFT keypoints and descriptors inside the dilated mask, on the image scaled so that its longer side is
    ``cfg.detect_side`` pixels, up by at most ``cfg.max_upscale`` (:data:`Features`)."""
    gray = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
    scale = min(cfg.detect_side / max(gray.shape), cfg.max_upscale)
    m = cv2.dilate(mask.astype(np.uint8) * 255, np.ones((5, 5), np.uint8))
    if scale != 1.0:
        size = (max(1, round(gray.shape[1] * scale)), max(1, round(gray.shape[0] * scale)))
        gray = cv2.resize(gray, size, interpolation=cv2.INTER_CUBIC if scale > 1 else cv2.INTER_AREA)
        m = cv2.resize(m, size, interpolation=cv2.INTER_NEAREST)
    kp, des = cv2.SIFT_create(contrastThreshold=cfg.contrast_threshold).detectAndCompute(gray, m)  # type: ignore[attr-defined]
    at = np.array([k.pt for k in kp], dtype=np.float64).reshape(-1, 2)
    # OpenCV's keypoints are in pixel-centre coordinates of the scaled image: map back
    sx, sy = gray.shape[1] / image.shape[1], gray.shape[0] / image.shape[0]
    xy = (at + 0.5) / np.array([sx, sy]) - 0.5
    return xy, des, at


def _verified(fi: Features, fj: Features, cfg: PointTrackConfig) -> tuple[I64, I64] | None:
    """The keypoint indices (in i, in j) of one pair's ratio-test matches that a RANSAC fundamental matrix
    keeps (``cfg.ransac_px`` in the detection frames), or None when fewer than ``cfg.min_pair_inliers``
    survive."""
    (_, di, xi), (_, dj, xj) = fi, fj
    if di is None or dj is None or len(xi) < cfg.min_pair_inliers or len(xj) < cfg.min_pair_inliers:
        return None
    knn = cv2.BFMatcher(cv2.NORM_L2).knnMatch(di, dj, k=2)
    good = [m[0] for m in knn if len(m) == 2 and m[0].distance < cfg.ratio * m[1].distance]
    if len(good) < max(cfg.min_pair_inliers, 8):
        return None
    a = np.array([g.queryIdx for g in good], dtype=np.int64)
    b = np.array([g.trainIdx for g in good], dtype=np.int64)
    cv2.setRNGSeed(0)  # each pair's RANSAC on its own draws (this thread's RNG): the same in any subset's order
    _, inl = cv2.findFundamentalMat(xi[a], xj[b], cv2.FM_RANSAC, cfg.ransac_px, 0.999)
    if inl is None:
        return None
    keep = inl.ravel() > 0
    return (a[keep], b[keep]) if keep.sum() >= cfg.min_pair_inliers else None


def point_tracks(
    images: Sequence[NDArray[np.uint8]],
    masks: Sequence[NDArray[np.bool_]],
    cfg: PointTrackConfig | None = None,
    pairs: Sequence[tuple[int, int]] | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> PointTracks:
    """Point tracks of ``images`` ((H, W, 3) RGB or (H, W) uint8) inside ``masks`` ((H, W) bool), see the
    module docstring; ``pairs`` ((i, j), i < j) limits the image pairs matched (default: every pair);
    ``progress(pairs matched, pairs)`` is called every 64 pairs and at the end."""
    cfg = cfg or PointTrackConfig()
    if len(images) != len(masks):
        raise InputError("masks", f"{len(masks)} masks for {len(images)} images")
    feats = [_detect(im, m, cfg) for im, m in zip(images, masks, strict=True)]
    n = len(images)
    todo = [(i, j) for i in range(n) for j in range(i + 1, n)] if pairs is None else sorted(set(pairs))
    links: list[tuple[int, int, I64, I64]] = []
    for k, (i, j) in enumerate(todo):
        v = _verified(feats[i], feats[j], cfg)
        if v is not None:
            links.append((i, j, *v))
        if progress is not None and ((k + 1) % 64 == 0 or k + 1 == len(todo)):
            progress(k + 1, len(todo))
    n_nodes = max([len(f[0]) for f in feats] + [1])
    tracks = chain_tracks(n_nodes, n, links, cfg.min_views)
    pts = np.full((n, len(tracks), 2), np.nan)
    for p, tr in enumerate(tracks):
        for img, k in tr:
            pts[img, p] = feats[img][0][k]
    pairs_kept = [(i, j, len(a)) for i, j, a, _ in links]
    return PointTracks(pts, np.array([len(f[0]) for f in feats], dtype=np.int64), pairs_kept)
