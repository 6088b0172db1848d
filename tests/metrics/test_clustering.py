"""Clustering metrics against hand-computed values."""

from __future__ import annotations

import pytest

from miner_core.metrics.clustering import clustering_scores, purity


def test_relabelled_partition_is_perfect() -> None:
    truth = [0, 0, 1, 1, 2, 2, 2]
    pred = ["c", "c", "a", "a", "b", "b", "b"]
    s = clustering_scores(truth, pred)
    assert s.nmi == pytest.approx(1.0) and s.ari == pytest.approx(1.0) and s.purity == 1.0
    assert s.n_clusters == 3


def test_purity_by_hand() -> None:
    # clusters: {0,0,1} -> 2 majority, {1,2} -> 1, {2} -> 1 : purity 4/6
    assert purity([0, 0, 1, 1, 2, 2], [5, 5, 5, 6, 6, 7]) == pytest.approx(4 / 6)


def test_unassigned_is_one_cluster() -> None:
    # leaving items out cannot inflate purity: all None forms one mixed cluster
    assert purity([0, 1, 2, 3], [None, None, None, None]) == pytest.approx(0.25)
    s = clustering_scores([0, 0, None, None], [1, 1, 2, 2])  # junk images as one class
    assert s.nmi == pytest.approx(1.0)


def test_single_cluster_nmi_zero_and_length_check() -> None:
    assert clustering_scores([0, 1, 2, 3], [0, 0, 0, 0]).nmi == pytest.approx(0.0)
    with pytest.raises(ValueError):
        clustering_scores([0, 1], [0])
