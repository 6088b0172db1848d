"""Shape clustering of global embeddings: agglomerative clustering with a distance-threshold sweep.

Embeddings (N, D) are optionally standardised (each column z-scored over the collection: the component
shared by every image carries no identity, and cosine distances between raw histogram-like or CLS
features are dominated by it), then clustered with agglomerative clustering (linkage and metric
configurable; average linkage on cosine distance by default). The dendrogram is built once and cut at
every threshold of the sweep; clusters with fewer than ``min_size`` images are unusable (the paper finds
clusters of 3-4 images tend to fail) and their images get no cluster. Among the thresholds that give at
least one usable cluster, the one kept has the highest mean silhouette coefficient of its cut (cosine;
on a sample of 5000 images for large collections); ties: more usable clusters, then the smaller
threshold.

Two paths (``method``):
  - ``full``: exact linkage on all pairs (scipy); O(N^2) memory, for collections up to ~10^4 images.
  - ``knn``: for large collections: each embedding's k nearest neighbours (faiss, on a PCA-reduced copy
    when D is large) form a sparse connectivity graph and the linkage only merges along it (scikit-learn's
    connectivity-constrained agglomeration), per connected component, with cosine distances of the PCA
    copy (``pca_dim`` dimensions). Images are only merged with their neighbourhoods, which is what a
    distance threshold small enough to give shapes does anyway.
  ``auto`` picks ``full`` up to ``full_max`` images.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray
from scipy.cluster.hierarchy import fcluster, linkage
from scipy.sparse import coo_matrix, csr_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial.distance import squareform

from miner_core.errors import InputError

log = logging.getLogger(__name__)

DEFAULT_THRESHOLDS = (0.3, 0.35, 0.4, 0.45, 0.5, 0.55, 0.6, 0.65, 0.7, 0.75, 0.8)


@dataclass(frozen=True)
class ClusterConfig:
    """Options of :func:`cluster_embeddings`.

    Attributes:
        thresholds: distance thresholds of the sweep (one value: a fixed threshold).
        min_size: smallest usable cluster.
        linkage: average, complete, single (or ward with the euclidean metric).
        metric: cosine (default) or euclidean.
        standardize: z-score the columns over the collection first.
        method: full, knn or auto.
        full_max: largest collection the auto method clusters exactly.
        knn: neighbours per image on the knn path.
        pca_dim: dimensions kept for the neighbour search when D is larger (knn path).
    """

    thresholds: tuple[float, ...] = DEFAULT_THRESHOLDS
    min_size: int = 5
    linkage: str = "average"
    metric: str = "cosine"
    standardize: bool = True
    method: Literal["auto", "full", "knn"] = "auto"
    full_max: int = 10000
    knn: int = 10
    pca_dim: int = 128

    def __post_init__(self) -> None:
        if not self.thresholds or any(t <= 0 for t in self.thresholds):
            raise InputError("--thresholds", f"need positive distance thresholds, got {self.thresholds}")
        if self.min_size < 1:
            raise InputError("--min-size", f"must be at least 1, got {self.min_size}")
        if self.linkage not in ("average", "complete", "single", "ward"):
            raise InputError("--linkage", f"must be average, complete, single or ward, got {self.linkage!r}")
        if self.metric not in ("cosine", "euclidean"):
            raise InputError("--metric", f"must be cosine or euclidean, got {self.metric!r}")
        if self.linkage == "ward" and self.metric != "euclidean":
            raise InputError("--linkage", "ward linkage needs the euclidean metric")
        if self.method not in ("auto", "full", "knn"):
            raise InputError("--method", f"must be auto, full or knn, got {self.method!r}")


@dataclass(frozen=True)
class ThresholdStats:
    """One threshold of the sweep: clusters formed, usable clusters, the images they hold, the mean
    silhouette coefficient of the cut (the selection criterion) and the images of its largest cluster,
    usable or not (what a sweep with no usable cluster at all came closest with)."""

    threshold: float
    n_clusters: int
    n_usable: int
    n_clustered: int
    silhouette: float = 0.0
    largest: int = 0


@dataclass(frozen=True)
class ClusteringResult:
    """Cluster of every image (-1: none), the threshold kept, the sweep, and the path taken.

    Attributes:
        labels: (N,) int64 cluster ids 0..K-1 (ordered by decreasing size), -1 for images in no usable cluster.
        threshold: the distance threshold kept.
        sweep: statistics of every threshold tried.
        method: "full" or "knn".
    """

    labels: NDArray[np.int64]
    threshold: float
    sweep: list[ThresholdStats] = field(default_factory=list)
    method: str = "full"

    @property
    def n_clusters(self) -> int:
        return int(self.labels.max() + 1) if len(self.labels) else 0

    def sizes(self) -> list[int]:
        """Images per cluster, by cluster id."""
        return [int((self.labels == k).sum()) for k in range(self.n_clusters)]


def prepare(X: NDArray[np.floating], cfg: ClusterConfig) -> NDArray[np.float32]:
    """(N, D) -> (N, D) float32: standardised columns (when ``cfg.standardize``) and, for the cosine metric,
    unit rows (so that cosine distance is 1 - dot product). Works on one float32 copy (statistics
    accumulated in float64), so that 10^5 x 1152 embeddings need ~0.5 GB beyond the input."""
    src = np.asarray(X)
    if src.ndim != 2 or len(src) == 0:
        raise InputError("embeddings", f"expected a non-empty (N, D) array, got shape {src.shape}")
    bad = ~np.isfinite(src).all(axis=1)
    if bad.any():
        raise InputError("embeddings", f"{int(bad.sum())} rows hold NaN or infinite values")
    X = np.empty(src.shape, dtype=np.float32)
    if cfg.standardize and len(src) > 1:
        mean = src.mean(axis=0, dtype=np.float64)
        std = src.std(axis=0, dtype=np.float64) + 1e-8
    else:
        mean, std = np.zeros(src.shape[1]), np.ones(src.shape[1])
    for a in range(0, len(src), 10000):  # float64 arithmetic, float32 storage, bounded temporaries
        X[a : a + 10000] = (src[a : a + 10000].astype(np.float64) - mean) / std
    if cfg.metric == "cosine":
        n = np.linalg.norm(X, axis=1, keepdims=True)
        X /= np.where(n > 0, n, 1.0)
    return X


def relabel(raw: NDArray[np.integer], min_size: int) -> NDArray[np.int64]:
    """Cluster ids of usable clusters (size >= ``min_size``) renumbered 0..K-1 by decreasing size (ties:
    first appearance); images of the other clusters get -1."""
    ids, first, counts = np.unique(raw, return_index=True, return_counts=True)
    order = sorted((i for i in range(len(ids)) if counts[i] >= min_size), key=lambda i: (-counts[i], first[i]))
    lut = {int(ids[i]): k for k, i in enumerate(order)}
    return np.array([lut.get(int(r), -1) for r in raw], dtype=np.int64)


def _silhouette(X: NDArray[np.float32], raw: NDArray[np.int64], metric: str, sample: int = 5000) -> float:
    """Mean silhouette coefficient of a flat clustering (on a seeded sample of at most ``sample`` rows);
    -1 when it is undefined (one cluster, or every image alone)."""
    from sklearn.metrics import silhouette_score

    k = len(np.unique(raw))
    if k < 2 or k >= len(raw):
        return -1.0
    n = min(sample, len(raw))
    return float(silhouette_score(X, raw, metric=metric, sample_size=n if n < len(raw) else None, random_state=0))


def _sweep(
    X: NDArray[np.float32], cuts: dict[float, NDArray[np.int64]], cfg: ClusterConfig, method: str
) -> ClusteringResult:
    stats = []
    best: tuple[tuple[float, int, float], float, NDArray[np.int64]] | None = None
    for t in sorted(cuts):
        raw = cuts[t]
        lab = relabel(raw, cfg.min_size)
        n_usable = int(lab.max() + 1)
        n_in = int((lab >= 0).sum())
        sil = _silhouette(X, raw, cfg.metric) if len(cuts) > 1 else 0.0
        _, sizes = np.unique(raw, return_counts=True)
        stats.append(ThresholdStats(t, len(sizes), n_usable, n_in, round(sil, 4), int(sizes.max())))
        key = (sil if n_usable > 0 else -2.0, n_usable, -t)
        if best is None or key > best[0]:
            best = (key, t, lab)
    assert best is not None
    return ClusteringResult(best[2], best[1], stats, method)


def _cluster_full(X: NDArray[np.float32], cfg: ClusterConfig) -> ClusteringResult:
    if cfg.metric == "cosine" and cfg.linkage != "ward":
        # unit rows: cosine distance = 1 - dot product, one BLAS product instead of pdist's loops
        D = 1.0 - X.astype(np.float64) @ X.astype(np.float64).T
        np.clip(D, 0.0, 2.0, out=D)
        np.fill_diagonal(D, 0.0)
        Z = linkage(squareform(D, checks=False), method=cfg.linkage)
        del D
    else:
        Z = linkage(X.astype(np.float64), method=cfg.linkage, metric=cfg.metric)
    cuts = {t: fcluster(Z, t, criterion="distance").astype(np.int64) for t in cfg.thresholds}
    return _sweep(X, cuts, cfg, "full")


def knn_graph(X: NDArray[np.float32], k: int, pca_dim: int, seed: int = 0) -> tuple[csr_matrix, NDArray[np.float32]]:
    """(N, N) symmetric sparse connectivity: each row's ``k`` nearest neighbours by inner product (unit
    rows: cosine), found with faiss (IVF when N is large) on a PCA-reduced copy when D > ``pca_dim``;
    returns the graph and the (N, d) rows it was built on (the PCA copy, re-normalised, or X)."""
    import faiss

    N, D = X.shape
    rng = np.random.default_rng(seed)
    Y = np.ascontiguousarray(X, dtype=np.float32)
    if D > pca_dim and N > pca_dim:
        pca = faiss.PCAMatrix(D, pca_dim)
        pca.train(Y[rng.choice(N, min(N, 20000), replace=False)])
        Y = pca.apply(Y)
        Y /= np.maximum(np.linalg.norm(Y, axis=1, keepdims=True), 1e-12)
    d = Y.shape[1]
    index: Any
    if N > 20000:
        nlist = int(4 * np.sqrt(N))
        index = faiss.IndexIVFFlat(faiss.IndexFlatIP(d), d, nlist, faiss.METRIC_INNER_PRODUCT)
        index.train(Y[rng.choice(N, min(N, 40 * nlist), replace=False)])
        index.add(Y)
        index.nprobe = 16
    else:
        index = faiss.IndexFlatIP(d)
        index.add(Y)
    _, nn = index.search(Y, min(k + 1, N))
    rows = np.repeat(np.arange(N), nn.shape[1])
    cols = nn.ravel()
    ok = cols >= 0
    A = coo_matrix((np.ones(int(ok.sum()), np.float32), (rows[ok], cols[ok])), shape=(N, N)).tocsr()
    return A.maximum(A.T).tocsr(), Y


def _cluster_knn(X: NDArray[np.float32], cfg: ClusterConfig) -> ClusteringResult:
    from sklearn.cluster import AgglomerativeClustering

    A, Y = knn_graph(X, cfg.knn, cfg.pca_dim)
    if cfg.metric == "euclidean":
        Y = X  # the PCA copy is re-normalised, which only suits the cosine metric
    n_comp, comp = connected_components(A, directed=False)
    cuts = {t: np.full(len(X), -1, np.int64) for t in cfg.thresholds}
    offset = 0
    for c in range(n_comp):
        idx = np.nonzero(comp == c)[0]
        if len(idx) < 2:
            for t in cfg.thresholds:
                cuts[t][idx] = offset
            offset += 1
            continue
        ag = AgglomerativeClustering(
            n_clusters=None,
            distance_threshold=max(cfg.thresholds),
            metric=cfg.metric,
            linkage=cfg.linkage,
            connectivity=A[idx][:, idx],
            compute_full_tree=True,
            compute_distances=True,
        ).fit(Y[idx])
        for t in cfg.thresholds:
            raw = _cut_children(ag.children_, ag.distances_, len(idx), t)
            cuts[t][idx] = raw + offset
        offset += len(idx)
    return _sweep(X, cuts, cfg, "knn")


def _cut_children(children: NDArray[np.integer], distances: NDArray[np.floating], n: int, t: float) -> NDArray:
    """Flat clusters of a scikit-learn merge tree cut at distance ``t`` (merges at distance <= t)."""
    parent = np.arange(2 * n - 1)

    def find(a: int) -> int:
        while parent[a] != a:
            parent[a] = parent[parent[a]]
            a = int(parent[a])
        return a

    for m, (a, b) in enumerate(children):
        if distances[m] <= t:
            parent[find(int(a))] = n + m
            parent[find(int(b))] = n + m
    return np.array([find(i) for i in range(n)], dtype=np.int64)


def cluster_embeddings(X: NDArray[np.floating], cfg: ClusterConfig | None = None) -> ClusteringResult:
    """Cluster (N, D) embeddings (see the module docstring)."""
    cfg = cfg or ClusterConfig()
    Xp = prepare(X, cfg)
    if len(Xp) == 1:
        lab = relabel(np.zeros(1, np.int64), cfg.min_size)
        one = ThresholdStats(cfg.thresholds[0], 1, int(lab.max() + 1), int((lab >= 0).sum()), largest=1)
        return ClusteringResult(lab, cfg.thresholds[0], [one])
    method = cfg.method if cfg.method != "auto" else ("full" if len(Xp) <= cfg.full_max else "knn")
    if method == "knn" and cfg.linkage == "ward":
        raise InputError("--linkage", "the knn path supports average, complete and single linkage")
    return _cluster_full(Xp, cfg) if method == "full" else _cluster_knn(Xp, cfg)
