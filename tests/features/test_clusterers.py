"""Shape clustering: agglomerative clustering with a threshold sweep, exact and kNN paths."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.cluster.hierarchy import fcluster, linkage
from sklearn.metrics import normalized_mutual_info_score

from miner_core.errors import InputError
from miner_core.features.clusterers import ClusterConfig, _cut_children, cluster_embeddings, prepare, relabel
from miner_core.synthetic.oracle_features import mixture_embeddings


class TestRelabel:
    def test_sizes_order_and_small_clusters(self) -> None:
        raw = np.array([7, 7, 3, 3, 3, 9, 7, 3])
        np.testing.assert_array_equal(relabel(raw, 3), [1, 1, 0, 0, 0, -1, 1, 0])
        np.testing.assert_array_equal(relabel(raw, 5), [-1] * 8)


class TestPrepare:
    def test_standardise_then_unit_rows(self) -> None:
        X = np.random.default_rng(0).normal(size=(20, 5)) * [1, 10, 100, 1, 1] + 50
        P = prepare(X, ClusterConfig())
        np.testing.assert_allclose(np.linalg.norm(P, axis=1), 1.0, rtol=1e-5)
        Z = (X - X.mean(0)) / X.std(0)
        np.testing.assert_allclose(P, Z / np.linalg.norm(Z, axis=1, keepdims=True), rtol=1e-4, atol=1e-6)

    @pytest.mark.parametrize("bad", [np.zeros((0, 3)), np.array([[1.0, np.nan]]), np.zeros(4)])
    def test_bad_input(self, bad: np.ndarray) -> None:
        with pytest.raises(InputError, match="embeddings"):
            prepare(bad, ClusterConfig())

    def test_bad_config(self) -> None:
        with pytest.raises(InputError, match="--linkage"):
            ClusterConfig(linkage="ward")
        with pytest.raises(InputError, match="--thresholds"):
            ClusterConfig(thresholds=())


class TestKnownStructure:
    def test_mixture_is_recovered(self) -> None:
        mix = mixture_embeddings(400, 256, 20, noise=0.6, seed=3)
        res = cluster_embeddings(mix.embeddings, ClusterConfig(min_size=5, standardize=False))
        pred = np.where(res.labels >= 0, res.labels, -1 - np.arange(len(res.labels)))
        assert normalized_mutual_info_score(mix.labels, pred) >= 0.95

    def test_threshold_sweep_keeps_the_threshold_with_most_usable_clusters(self) -> None:
        # three tight groups of 6 on orthogonal axes, plus 2 stragglers: cosine distance 1 between groups,
        # ~0.02 within; at 0.05 there are 3 usable clusters; at 1.5 everything merges into one
        rng = np.random.default_rng(0)
        X = np.concatenate([np.eye(8)[k] + 0.1 * rng.normal(size=(6, 8)) * np.eye(8)[k + 3] for k in range(3)])
        X = np.concatenate([X, np.eye(8)[[6, 7]]])
        res = cluster_embeddings(X, ClusterConfig(thresholds=(0.001, 0.05, 1.5), min_size=5, standardize=False))
        assert res.threshold == 0.05 and res.n_clusters == 3 and res.sizes() == [6, 6, 6]
        assert list(res.labels[-2:]) == [-1, -1]
        stats = {s.threshold: s for s in res.sweep}
        assert stats[0.001].n_usable == 0 and stats[1.5].n_usable == 1 and stats[0.05].n_clustered == 18
        assert (stats[0.05].largest, stats[1.5].largest) == (6, 20) and stats[0.001].largest < 6  # a group; all

    def test_no_usable_cluster_says_how_near_it_came(self) -> None:
        """A sweep with no cluster of ``min_size`` images: the grouping is empty, and its reason names the
        largest cluster of any threshold (the three groups of 6 of the test above, with a minimum of 7 and
        no threshold that merges them) and what to do."""
        from miner_core.features.grouping import Grouping, no_cluster_reason

        rng = np.random.default_rng(0)
        X = np.concatenate([np.eye(8)[k] + 0.1 * rng.normal(size=(6, 8)) * np.eye(8)[k + 3] for k in range(3)])
        res = cluster_embeddings(X, ClusterConfig(thresholds=(0.001, 0.05, 0.5), min_size=7, standardize=False))
        g = Grouping([f"{i}.jpg" for i in range(18)], res, "silhouette", skipped=[("bad.jpg", "not decodable")])
        data = g.to_json()
        assert data["clusters"] == [] and res.n_clusters == 0
        assert no_cluster_reason(data, 7) == (
            "no group of at least 7 images that look alike at any distance threshold of the sweep: the largest "
            "group held 6 of the 18 images used; lower the minimum cluster size (--min-size, min_size) or add "
            "more views of each object"
        )
        found = cluster_embeddings(X, ClusterConfig(thresholds=(0.05,), min_size=6, standardize=False))
        assert no_cluster_reason(Grouping(g.names, found, "silhouette").to_json(), 6) is None
        nothing = {"clusters": [], "images": [{"file": "a.jpg", "cluster": None, "skipped": "not decodable"}]}
        assert no_cluster_reason(nothing, 5) is not None and "no image could be used" in str(
            no_cluster_reason(nothing, 5)
        )

    def test_full_path_equals_scipy(self) -> None:
        mix = mixture_embeddings(120, 32, 6, noise=0.9, seed=1)
        cfg = ClusterConfig(thresholds=(0.6,), min_size=1, standardize=False)
        res = cluster_embeddings(mix.embeddings, cfg)
        X = prepare(mix.embeddings, cfg).astype(np.float64)
        ref = fcluster(linkage(X, method="average", metric="cosine"), 0.6, criterion="distance")
        assert normalized_mutual_info_score(ref, res.labels) == pytest.approx(1.0)

    def test_knn_path_agrees_with_full_on_separated_data(self) -> None:
        mix = mixture_embeddings(600, 64, 30, noise=0.5, seed=2)
        full = cluster_embeddings(mix.embeddings, ClusterConfig(method="full", standardize=False))
        knn = cluster_embeddings(mix.embeddings, ClusterConfig(method="knn", standardize=False, knn=10))
        assert knn.method == "knn" and full.method == "full"
        assert normalized_mutual_info_score(full.labels, knn.labels) >= 0.99

    def test_cut_children_matches_fcluster(self) -> None:
        from sklearn.cluster import AgglomerativeClustering

        X = mixture_embeddings(60, 8, 4, noise=0.8, seed=4).embeddings
        ag = AgglomerativeClustering(
            n_clusters=None, distance_threshold=0.0, linkage="average", metric="cosine", compute_distances=True
        ).fit(X)
        ref = fcluster(linkage(X.astype(np.float64), "average", metric="cosine"), 0.5, criterion="distance")
        got = _cut_children(ag.children_, ag.distances_, len(X), 0.5)
        assert normalized_mutual_info_score(ref, got) == pytest.approx(1.0)

    def test_single_image(self) -> None:
        res = cluster_embeddings(np.ones((1, 4)), ClusterConfig(min_size=1))
        assert list(res.labels) == [0]
