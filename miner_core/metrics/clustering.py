"""Clustering quality against ground-truth instances: NMI, ARI and purity.

Labels are any hashables. ``None`` in the prediction (an image left out of every cluster) is one
'unassigned' cluster, so leaving images out cannot inflate purity; ``None`` in the truth (a junk image)
is one 'junk' class.
"""

from __future__ import annotations

from collections.abc import Hashable, Sequence
from dataclasses import dataclass

import numpy as np
from sklearn.metrics import adjusted_rand_score, normalized_mutual_info_score
from sklearn.metrics.cluster import contingency_matrix


@dataclass(frozen=True)
class ClusteringScores:
    """NMI (arithmetic normalisation, as scikit-learn), ARI and purity, each in [0, 1] (ARI may be < 0)."""

    nmi: float
    ari: float
    purity: float
    n_items: int
    n_clusters: int


def _encode(labels: Sequence[Hashable | None]) -> np.ndarray:
    index: dict[object, int] = {}
    return np.array([index.setdefault(("__none__",) if x is None else x, len(index)) for x in labels])


def purity(truth: Sequence[Hashable | None], pred: Sequence[Hashable | None]) -> float:
    """Share of items that belong to the majority true class of their predicted cluster."""
    if len(truth) == 0:
        raise ValueError("purity of an empty labelling")
    c = contingency_matrix(_encode(truth), _encode(pred))
    return float(c.max(axis=0).sum() / c.sum())


def clustering_scores(truth: Sequence[Hashable | None], pred: Sequence[Hashable | None]) -> ClusteringScores:
    """NMI, ARI and purity of ``pred`` against ``truth`` (same length, same item order)."""
    if len(truth) != len(pred):
        raise ValueError(f"truth has {len(truth)} labels, prediction {len(pred)}")
    t, p = _encode(truth), _encode(pred)
    return ClusteringScores(
        nmi=float(normalized_mutual_info_score(t, p)),
        ari=float(adjusted_rand_score(t, p)),
        purity=purity(truth, pred),
        n_items=len(t),
        n_clusters=len(set(p.tolist())),
    )
