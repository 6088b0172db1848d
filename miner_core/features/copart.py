"""Co-part keypoints within a cluster (paper Sec. 3.2; the part co-segmentation of dino-vit-features).

Steps, for the F images of one cluster:
  1. dense features (F, h, w, C) on the (strided) patch grid (DINO: the key facet of the last layer),
     each descriptor L2-normalised;
  2. co-segmentation: k-means over the descriptors of all images (fixed K, or the elbow rule: the
     smallest K whose inertia falls by less than ``1 - elbow`` relative to K - 1), then saliency voting:
     a segment is salient in an image when the mean saliency of its cells there reaches
     ``saliency_threshold``, and foreground when it is salient in at least ``vote_ratio`` of the images
     it appears in;
  3. parts: k-means over the foreground descriptors only (as dino-vit-features' part co-segmentation:
     clustering everything at once spends the clusters on the background); each image in which a part
     segment has at least ``min_cells`` cells up-votes it; segments up-voted by at least ``vote_ratio``
     of the images are candidates, and the ``n_keep`` most up-voted are kept (paper: 8);
  4. per image, the bounding-box centre of each kept segment's cells is a keypoint, missing where the
     segment is absent or has fewer than ``min_cells`` cells.

Frames: cells and their centres as in :mod:`miner_core.features.grid`, in model-input pixels;
:func:`keypoints_from_backbone` maps the keypoints back to each original image.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import NDArray
from sklearn.cluster import KMeans

from miner_core.errors import InputError
from miner_core.features.backbones import Backbone
from miner_core.features.dense import object_features
from miner_core.features.grid import cell_centres

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class CopartConfig:
    """Options of the co-part segmentation (defaults: dino-vit-features' co-segmentation and the paper).

    Attributes:
        n_segments: K of the part k-means; None: the elbow rule over ``2..max_segments``.
        n_foreground_segments: K of the co-segmentation k-means (None: the elbow rule).
        max_segments: the largest K the elbow rule tries.
        elbow: elbow-rule ratio.
        saliency_threshold: mean saliency that makes a segment salient in an image.
        vote_ratio: share of images that must vote a segment salient.
        n_keep: segments kept (the keypoints per image).
        min_cells: fewest cells of a segment in an image for it to give a keypoint there.
        layer, facet, stride: which dense features of the backbone (DINO ViT-S/8: last layer, key, stride 4).
        object_crop: with masks, each image enters the backbone as the square around its silhouette (plus
            ``crop_margin`` of its size each side, padded where it leaves the photo) instead of the centre crop
            of the whole photo: a small object in a large or non-square photo keeps its patches, and no part
            of it is cropped away. None (default): on for the ViTs, off for the silhouette stand-in (chosen on
            world seed 11, 6 x 8 views at 128 px: parts recovered within 5 % 0.341 -> 0.416 for
            dinov2_vits14_focus, 0.422 -> 0.335 for the stand-in, whose descriptors read the whole frame).
        seed: k-means seed.
    """

    n_segments: int | None = None
    n_foreground_segments: int | None = None
    max_segments: int = 16
    elbow: float = 0.975
    saliency_threshold: float = 0.065
    vote_ratio: float = 0.75
    n_keep: int = 8
    min_cells: int = 2
    layer: int = -1
    facet: str = "key"
    stride: int | None = 4
    object_crop: bool | None = None
    crop_margin: float = 0.1
    seed: int = 0


@dataclass(frozen=True)
class CopartResult:
    """Co-part segmentation of a cluster and its keypoints.

    Attributes:
        segments: (F, h, w) int64 part segment of every cell, -1 for background.
        kept: (P,) the kept segment ids, most up-voted first (keypoint p belongs to segment kept[p]).
        votes: (K,) images in which each part segment appears (with at least ``min_cells`` cells).
        points: (F, P, 2) keypoints in model-input pixels (u, v), NaN where missing.
        n_segments: K used.
    """

    segments: NDArray[np.int64]
    kept: NDArray[np.int64]
    votes: NDArray[np.int64]
    points: NDArray[np.float64]
    n_segments: int

    @property
    def visible(self) -> NDArray[np.bool_]:
        """(F, P) True where a keypoint exists."""
        return np.asarray(np.isfinite(self.points).all(axis=2))


def _kmeans(X: NDArray[np.float32], k: int, seed: int) -> tuple[NDArray[np.int64], float]:
    km = KMeans(n_clusters=k, n_init=3, random_state=seed).fit(X)
    return km.labels_.astype(np.int64), float(km.inertia_)


def choose_segments(X: NDArray[np.float32], cfg: CopartConfig) -> tuple[NDArray[np.int64], int]:
    """k-means labels of the descriptors ``X`` (M, C) with K fixed or by the elbow rule; returns (labels, K)."""
    if cfg.n_segments is not None:
        k = min(cfg.n_segments, len(X))
        return _kmeans(X, k, cfg.seed)[0], k
    labels, prev = _kmeans(X, 2, cfg.seed)
    k_used = 2
    for k in range(3, min(cfg.max_segments, len(X)) + 1):
        lab, inertia = _kmeans(X, k, cfg.seed)
        if prev > 0 and inertia / prev > cfg.elbow:
            break
        labels, prev, k_used = lab, inertia, k
    return labels, k_used


def copart_segments(
    features: NDArray[np.floating], saliency: NDArray[np.floating], patch: int, stride: int, cfg: CopartConfig
) -> CopartResult:
    """Co-part segmentation and keypoints from dense ``features`` (F, h, w, C) and ``saliency`` (F, h, w)
    on a grid of the given ``patch`` and ``stride`` (see the module docstring)."""
    F, h, w, C = features.shape
    if saliency.shape != (F, h, w):
        raise InputError("saliency", f"expected shape {(F, h, w)}, got {saliency.shape}")
    if F < 2:
        raise InputError("cluster", f"co-part segmentation needs at least 2 images, got {F}")
    X = np.asarray(features, dtype=np.float32).reshape(-1, C)
    X = X / np.maximum(np.linalg.norm(X, axis=1, keepdims=True), 1e-12)
    sal = np.asarray(saliency, dtype=np.float64).reshape(F, -1)
    # stage 1, co-segmentation: segments of all descriptors, foreground = the salient segments
    labels, K1 = choose_segments(X, replace(cfg, n_segments=cfg.n_foreground_segments))
    seg1 = labels.reshape(F, -1)
    salient = np.zeros((F, K1), bool)
    present = np.zeros((F, K1), bool)
    for i in range(F):
        counts = np.bincount(seg1[i], minlength=K1)
        sums = np.bincount(seg1[i], weights=sal[i], minlength=K1)
        present[i] = counts > 0
        salient[i] = present[i] & (sums / np.maximum(counts, 1) >= cfg.saliency_threshold)
    fg_votes = salient.sum(0)
    fg_segments = np.nonzero(fg_votes >= cfg.vote_ratio * np.maximum(present.sum(0), 1))[0]
    fg = np.isin(seg1, fg_segments)
    if fg.sum() < 2:
        raise InputError("cluster", "no salient segment: the images show no common foreground")
    # stage 2, parts: segments of the foreground descriptors; a part is up-voted by each image it appears in
    Xf = X[fg.ravel()]
    plabels, K = choose_segments(Xf, cfg)
    seg = np.full(F * h * w, -1, np.int64)
    seg[fg.ravel()] = plabels
    seg = seg.reshape(F, h, w)
    counts = np.stack([np.bincount(seg[i][seg[i] >= 0].ravel(), minlength=K) for i in range(F)])
    votes = (counts >= cfg.min_cells).sum(0)
    cand = [int(k) for k in np.argsort(-votes, kind="stable") if votes[k] >= cfg.vote_ratio * F]
    kept = np.array(cand[: cfg.n_keep], dtype=np.int64)
    pts = np.full((F, len(kept), 2), np.nan)
    for i in range(F):
        for p, k in enumerate(kept):
            rr, cc = np.nonzero(seg[i] == k)
            if len(rr) < cfg.min_cells:
                continue
            r_mid = (rr.min() + rr.max()) / 2.0
            c_mid = (cc.min() + cc.max()) / 2.0
            pts[i, p] = [cell_centres(c_mid, patch, stride), cell_centres(r_mid, patch, stride)]
    return CopartResult(seg, kept, votes.astype(np.int64), pts, K)


@dataclass(frozen=True)
class ClusterKeypoints:
    """Keypoints of a cluster in each original image's pixel frame: ``points`` (F, P, 2), NaN = missing,
    and the segmentation they came from."""

    points: NDArray[np.float64]
    copart: CopartResult


def fitting_stride(stride: int, patch: int, size: int) -> int:
    """``stride`` when it divides both the patch and ``size - patch``; else the divisor of the patch that
    does, nearest to ``stride`` in ratio (the larger on a tie): DINO's stride 4 of patch 8 becomes 7 for a
    patch of 14 at 224 px (a 31 x 31 grid, as dense as 4 of 8 relative to the patch)."""
    fits = [s for s in range(1, patch + 1) if patch % s == 0 and (size - patch) % s == 0]
    if stride in fits:
        return stride
    return min(fits, key=lambda s: (abs(np.log(s / stride)), -s))


def keypoints_from_backbone(
    images: Sequence[NDArray[np.uint8]],
    backbone: Backbone,
    masks: Sequence[NDArray[np.bool_]] | None = None,
    cfg: CopartConfig | None = None,
    batch_size: int = 8,
) -> ClusterKeypoints:
    """Co-part keypoints of a cluster's (H_i, W_i, 3) images, in each image's own pixel frame. With masks,
    the images are masked first (the paper masks LAION images with IS-Net before part segmentation)."""
    cfg = cfg or CopartConfig()
    size, patch = backbone.image_size, backbone.patch_size
    stride = fitting_stride(cfg.stride or patch, patch, size)
    if stride != (cfg.stride or patch):
        log.info("stride %s does not fit %s (patch %d, input %d px); using %d", cfg.stride, backbone.name, patch,
                 size, stride)  # fmt: skip
    crop = cfg.object_crop if cfg.object_crop is not None else backbone.name != "silhouette"
    dense = object_features(images, backbone, masks, cfg.layer, cfg.facet, stride, crop, cfg.crop_margin,
                            batch_size=batch_size)  # fmt: skip
    assert dense.saliency is not None
    res = copart_segments(dense.features, dense.saliency, patch, stride, cfg)
    pts = np.full_like(res.points, np.nan)
    for i in range(len(images)):
        vis = np.isfinite(res.points[i]).all(1)
        if vis.any():
            pts[i, vis] = dense.to_original(i, res.points[i, vis])
    return ClusterKeypoints(pts, res)
