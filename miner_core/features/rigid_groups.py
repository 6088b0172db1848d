"""Rigid groups: the images that point tracks register into one rigid reconstruction, and the cluster merges
they imply.

Beyond the paper. The embedding clusters of one physical object's photographs split by viewpoint (the
middlebury-dino's 24 photos fall into clusters of 9-11 and 6-7 images, the rest in none), and a small
cluster cannot place its cameras by point tracks (the 7-photo one shares 11 tracks) so it falls back to
co-part keypoints (65 deg, F1 0.63). Photographs that register together -- each view seeing at least
``min_support`` reconstructed point tracks of one incremental reconstruction -- show one rigid object,
whatever their embeddings say; this is how structure-from-motion systems group images.

Method: SIFT point tracks (:func:`~miner_core.features.point_tracks.point_tracks`) over every pair of the
folder's masked images when there are at most ``all_pairs_max`` of them, else over each image's
``neighbours`` nearest by embedding (retrieval, O(N k) pairs); then rigid groups, found one after the other
by :func:`~miner_core.geometry.incremental.incremental_factorization` on the images no earlier group placed,
until no three remaining images share ``min_support`` tracks; a view keeps its place only with
``min_support`` inlier tracks after the outliers are rejected, connected to the group's other views by
inlier tracks they share (:func:`rigid_groups`). Merges (:func:`merge_by_groups`): a group
holding at least ``min_views`` images of each of two clusters joins them; its unclustered images join the
cluster it holds ``min_views`` of; a group of ``min_size`` images that holds no cluster becomes one. A
single image of a cluster placed in another cluster's group (a mis-clustered view) moves nothing.
"""

from __future__ import annotations

import time
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from miner_core.errors import InputError

F32 = NDArray[np.float32]
I64 = NDArray[np.int64]


@dataclass(frozen=True)
class RigidGroupConfig:
    """Settings of :func:`register_clusters`.

    Attributes:
        all_pairs_max: match every pair of images up to this many images (1128 pairs at 48: about 20 s for
            320 x 240 photos on 2 CPU cores), else each image with its ``neighbours`` nearest by embedding.
        neighbours: images matched per image beyond ``all_pairs_max``.
        min_support: reconstructed tracks a view must see to join a group (the point-track cameras' 16).
        min_views: images of a cluster a group must hold to merge it or take in unclustered images.
        min_size: images of a group holding no cluster for it to become one (the clusterer's min_size).
    """

    all_pairs_max: int = 48
    neighbours: int = 24
    min_support: int = 16
    min_views: int = 2
    min_size: int = 5

    def __post_init__(self) -> None:
        if self.min_views < 1 or self.min_size < 3 or self.neighbours < 1 or self.min_support < 4:
            raise InputError("rigid groups", f"min_views >= 1, min_size >= 3, neighbours >= 1 and "
                             f"min_support >= 4 are needed, got {self}")  # fmt: skip


@dataclass
class Regrouping:
    """What :func:`register_clusters` found and changed.

    Attributes:
        labels: (N,) the new cluster of every image (-1: none), ids by decreasing size.
        groups: image indices of every rigid group, in the order found.
        merges: the clusters (ids before) each new cluster was made of, for those made of two or more.
        attached: (image index, new cluster) of every unclustered image a group brought in.
        created: new clusters made from groups that held no cluster.
        pairs, verified_pairs, tracks: image pairs matched, those verified, and the tracks chained.
        seconds: wall time.
    """

    labels: I64
    groups: list[list[int]] = field(default_factory=list)
    merges: list[list[int]] = field(default_factory=list)
    attached: list[tuple[int, int]] = field(default_factory=list)
    created: list[int] = field(default_factory=list)
    pairs: int = 0
    verified_pairs: int = 0
    tracks: int = 0
    seconds: float = 0.0


def candidate_pairs(embeddings: F32 | None, n: int, cfg: RigidGroupConfig) -> list[tuple[int, int]]:
    """Image pairs (i < j) to match: every pair of the ``n`` images up to ``cfg.all_pairs_max``, else each
    image with its ``cfg.neighbours`` nearest rows of ``embeddings`` ((n, D) unit rows: cosine similarity)."""
    if n <= cfg.all_pairs_max:
        return [(i, j) for i in range(n) for j in range(i + 1, n)]
    if embeddings is None or len(embeddings) != n:
        raise InputError("embeddings", f"retrieval pairs for {n} images need their {n} embeddings")
    k = min(cfg.neighbours, n - 1)
    out: set[tuple[int, int]] = set()
    for a in range(0, n, 1024):  # bounded (1024, n) similarity blocks
        sim = embeddings[a : a + 1024] @ embeddings.T
        sim[np.arange(len(sim)), np.arange(a, a + len(sim))] = -np.inf
        near = np.argpartition(-sim, k - 1, axis=1)[:, :k]
        for r, row in enumerate(near):
            out.update((min(a + r, int(j)), max(a + r, int(j))) for j in row)
    return sorted(out)


def rigid_groups(points_2d: NDArray[np.float64], min_support: int) -> list[list[int]]:
    """The images (rows of ``points_2d``, (F, P, 2) tracks in pixels, NaN where unseen) that incremental
    factorizations place, one group after the other on the images not yet placed; groups of 3 or more.

    A reconstruction is only evidence where its views share inlier tracks: after the outliers are rejected, a
    placed view with fewer than ``min_support`` inlier tracks leaves, and so do the views outside the largest
    set connected by pairs sharing ``min_support // 2`` of them (two objects glued by false matches fit each
    its own views, and the false tracks are rejected); those views stay for the later groups."""
    from miner_core.geometry.incremental import incremental_factorization

    pts = np.array(points_2d, dtype=np.float64)
    groups: list[list[int]] = []
    while True:
        try:
            inc = incremental_factorization(pts, min_support=min_support)
        except InputError:
            return groups
        views = inc.views[_connected(inc.factorization.inliers, min_support)]
        if len(views) < 3:
            return groups
        groups.append(sorted(int(v) for v in views))
        pts[views] = np.nan


def _connected(inliers: NDArray[np.bool_], min_support: int) -> NDArray[np.bool_]:
    """(V,) the views of ``inliers`` ((V, Q) inlier observations) with ``min_support`` inlier tracks that lie in
    the largest component of the graph joining two of them that share ``min_support // 2``."""
    from scipy.sparse.csgraph import connected_components

    ok = inliers.sum(1) >= min_support
    inl = inliers.astype(np.int64) * ok[:, None]
    shared = inl @ inl.T
    _, comp = connected_components(shared >= max(min_support // 2, 1), directed=False)
    sizes = np.bincount(comp, weights=ok)
    return np.asarray(ok & (comp == int(np.argmax(sizes))), dtype=bool)


def merge_by_groups(labels: I64, groups: Sequence[Sequence[int]], cfg: RigidGroupConfig) -> Regrouping:
    """Cluster labels ((N,), -1: none) merged by rigid ``groups`` (the module docstring); groups are taken in
    order, each counting images by the clusters as merged so far."""
    from scipy.cluster.hierarchy import DisjointSet

    sets = DisjointSet(int(c) for c in np.unique(labels) if c >= 0)
    cur = np.asarray(labels, dtype=np.int64).copy()
    fresh = int(cur.max(initial=-1)) + 1
    attached, created = [], []
    for g in groups:
        held = Counter(sets[int(cur[i])] for i in g if cur[i] >= 0)
        big = sorted(c for c, k in held.items() if k >= cfg.min_views)
        if big:
            for c in big[1:]:
                sets.merge(big[0], c)
            free = [i for i in g if cur[i] < 0]
            cur[free] = big[0]
            attached += free
        elif not held and len(g) >= cfg.min_size:
            sets.add(fresh)
            cur[list(g)] = fresh
            created.append(fresh)
            fresh += 1
        cur = np.array([sets[int(c)] if c >= 0 else -1 for c in cur], dtype=np.int64)
    made = sorted({sets[c] for c in created})  # a created cluster that a later group merged: its set's root
    return _renumbered(np.asarray(labels), cur, [list(map(int, g)) for g in groups], attached, made)


def _renumbered(
    before: I64, after: I64, groups: list[list[int]], attached: list[int], created: list[int]
) -> Regrouping:
    """``after``'s clusters renumbered by decreasing size (ties: the lower old id first), with the merges
    (old ids per new cluster made of two or more), attached images and created clusters in the new ids."""
    ids = [int(c) for c in np.unique(after) if c >= 0]
    order = sorted(ids, key=lambda c: (-int((after == c).sum()), c))
    new = {c: k for k, c in enumerate(order)}
    labels = np.array([new[int(c)] if c >= 0 else -1 for c in after], dtype=np.int64)
    merges = []
    for c in order:
        old = sorted({int(b) for b in before[after == c] if b >= 0})
        if len(old) > 1:
            merges.append(old)
    return Regrouping(labels, groups, merges, [(i, int(labels[i])) for i in attached], [new[c] for c in created])


def register_clusters(
    images: Sequence[NDArray[np.uint8]],
    masks: Sequence[NDArray[np.bool_]],
    labels: I64,
    embeddings: F32 | None = None,
    cfg: RigidGroupConfig | None = None,
    progress: Callable[[str, int, int], None] | None = None,
) -> Regrouping:
    """Rigid groups of ``images`` ((H, W, 3) uint8) inside ``masks`` ((H, W) bool) and the clusters ``labels``
    ((N,), -1: none) merged by them (the module docstring); ``embeddings`` ((N, D) unit rows) choose the
    pairs beyond ``cfg.all_pairs_max`` images; ``progress("register", pairs matched, pairs)``."""
    from miner_core.features.point_tracks import point_tracks

    cfg = cfg or RigidGroupConfig()
    if not (len(images) == len(masks) == len(labels)):
        raise InputError("rigid groups", f"{len(images)} images, {len(masks)} masks and {len(labels)} labels")
    t0 = time.perf_counter()
    pairs = candidate_pairs(embeddings, len(images), cfg)
    matched = (lambda done, total: progress("register", done, total)) if progress else None
    tracks = point_tracks(images, masks, pairs=pairs, progress=matched)
    groups = rigid_groups(tracks.points, cfg.min_support)
    out = merge_by_groups(np.asarray(labels, dtype=np.int64), groups, cfg)
    out.pairs, out.verified_pairs, out.tracks = len(pairs), len(tracks.pairs), int(tracks.points.shape[1])
    out.seconds = time.perf_counter() - t0
    return out
