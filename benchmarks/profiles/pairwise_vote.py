"""Do the silhouette anneals agree view pair by view pair? Relative rotations voted over the runs (issue 16)

``consensus_anneal.py`` keeps, per cluster, the rotations of :data:`consensus_anneal.RUNS` independent
silhouette anneals. A run that is 50 degrees off as a whole may still have some of its views right relative
to each other, and different runs other views. The relative rotation of two views, ``Q_ij = R_i R_j^T``,
needs no alignment between runs. For every pair the runs' ``Q_ij`` are voted: the one with the most others
within :data:`AGREE_DEG` is the pair's mode, the chordal mean of its supporters the pair's estimate, and the
number of supporters its weight. The cameras are then the spectral rotation average of the weighted pairs
(the top three eigenvectors of the ``3V x 3V`` matrix of blocks ``w_ij Q_ij``, each 3 x 3 block projected to
a rotation; Arrigoni et al. 2016), measured against the truth like every run (the median rotation error
after one robust global alignment). Also per cluster: the share of pairs whose mode lies within 15 degrees of
the true relative rotation, against the share of a random run's pairs.

No search runs here; it reads ``benchmarks/profiles/consensus-anneal.json`` (or the file named). Nothing is tuned
(:data:`AGREE_DEG` was set before reading any result). Writes ``benchmarks/profiles/pairwise-vote.md`` and
``.json``. Run: ``.venv/bin/python benchmarks/profiles/pairwise_vote.py [consensus-anneal-silhouette.json]``.
"""

import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from miner_core.bench.common import summary_bullets
from miner_core.metrics.cameras import rotation_errors

AGREE_DEG = 15.0


def project_so3(m: np.ndarray) -> np.ndarray:
    """The rotation nearest ``m`` (3, 3) in the Frobenius norm."""
    u, _, vt = np.linalg.svd(m)
    return u @ np.diag([1.0, 1.0, float(np.linalg.det(u @ vt))]) @ vt


def angle_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Angles (degrees) between rotations ``a`` (..., 3, 3) and ``b`` (..., 3, 3)."""
    tr = np.einsum("...ij,...ij->...", a, b)
    return np.degrees(np.arccos(np.clip((tr - 1.0) / 2.0, -1.0, 1.0)))


def vote(runs: np.ndarray, agree_deg: float = AGREE_DEG) -> tuple[np.ndarray, np.ndarray]:
    """Per pair (i, j) of views the voted relative rotation and its support.

    Args:
        runs: (K, V, 3, 3) world-to-camera rotations of K runs.
    Returns:
        Q: (V, V, 3, 3) voted ``R_i R_j^T`` (identity on the diagonal); w: (V, V) supporters (K on the diagonal).
    """
    K, V = runs.shape[:2]
    rel = np.einsum("kiab,kjcb->ijkac", runs, runs)  # (V, V, K, 3, 3): R_i R_j^T per run
    Q = np.tile(np.eye(3), (V, V, 1, 1))
    w = np.zeros((V, V))
    for i in range(V):
        for j in range(V):
            if i == j:
                w[i, j] = K
                continue
            d = angle_deg(rel[i, j][:, None], rel[i, j][None, :])  # (K, K)
            close = d <= agree_deg
            m = int(np.argmax(close.sum(1) - 1e-3 * np.median(d, 1)))
            Q[i, j] = project_so3(rel[i, j][close[m]].sum(0))
            w[i, j] = close[m].sum()
    return Q, w


def spectral_average(Q: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Absolute rotations (V, 3, 3) from weighted relative ones ``Q_ij ~ R_i R_j^T``: the top three eigenvectors
    of the block matrix ``[w_ij Q_ij]``, each view's 3 x 3 block projected to a rotation (up to one global
    rotation or reflection, which the error's alignment takes out)."""
    V = len(Q)
    M = (w[:, :, None, None] * Q).transpose(0, 2, 1, 3).reshape(3 * V, 3 * V)
    M = 0.5 * (M + M.T)
    _, vecs = np.linalg.eigh(M)
    X = vecs[:, -3:] * np.sqrt(V)
    blocks = X.reshape(V, 3, 3)
    if np.linalg.det(blocks).mean() < 0:  # the eigenvectors' sign: make the blocks proper
        blocks = blocks @ np.diag([1.0, 1.0, -1.0])
    return np.stack([project_so3(b) for b in blocks])


def error_deg(R: np.ndarray, truth: np.ndarray) -> float:
    return round(float(rotation_errors(R, truth, allow_reflection=False, robust=True).median_deg), 1)


def pair_share(rel_est: np.ndarray, rel_true: np.ndarray, within: float = 15.0) -> float:
    """Share of the off-diagonal pairs whose relative rotation lies within ``within`` degrees of the truth's."""
    V = len(rel_true)
    off = ~np.eye(V, dtype=bool)
    return round(float((angle_deg(rel_est, rel_true)[off] <= within).mean()), 3)


def cluster_row(row: dict[str, Any]) -> dict[str, Any]:
    runs, truth = np.asarray(row["runs_R"]), np.asarray(row["truth_R"])
    Q, w = vote(runs)
    voted = spectral_average(Q, w)
    rel_true = np.einsum("iab,jcb->ijac", truth, truth)
    run_shares = [pair_share(np.einsum("iab,jcb->ijac", r, r), rel_true) for r in runs]
    off = ~np.eye(len(truth), dtype=bool)
    return {
        "seed": row["seed"],
        "instance": row["instance"],
        "family": row["family"],
        "texture": row["texture"],
        "runs_median_deg": row["runs_median_deg"],
        "medoid_deg": row["medoid_deg"],
        "best_deg": row["best_deg"],
        "voted_deg": error_deg(voted, truth),
        "pairs_within_15_voted": pair_share(Q, rel_true),
        "pairs_within_15_run_median": float(np.median(run_shares)),
        "support_median": float(np.median(w[off])),
    }


def main(source: str = "consensus-anneal.json") -> None:
    """Votes the runs of ``source`` (``consensus-anneal.json``, the true translations, or
    ``consensus-anneal-silhouette.json``); the outputs take its suffix."""
    src = json.loads(Path(f"benchmarks/profiles/{source}").read_text())
    suffix = source.removeprefix("consensus-anneal").removesuffix(".json")
    rows = [cluster_row(r) for r in src["rows"]]
    keys = ["runs_median_deg", "medoid_deg", "voted_deg", "best_deg", "pairs_within_15_voted",
            "pairs_within_15_run_median"]  # fmt: skip
    summary = {}
    for name, seeds in (("studied (601, 602)", (601, 602)), ("held out (701, 702)", (701, 702))):
        rs = [r for r in rows if r["seed"] in seeds]
        if rs:
            summary[name] = {"clusters": len(rs)} | {k: float(np.median([r[k] for r in rs])) for k in keys}
    out = {"source": source, "agree_deg": AGREE_DEG, "summary": summary, "rows": rows}
    Path(f"benchmarks/profiles/pairwise-vote{suffix}.json").write_text(json.dumps(out, indent=1))
    lines = [
        "# Relative rotations voted over the silhouette anneals (issue 16)",
        "",
        f"{time.strftime('%Y-%m-%d')}, from `{source}` ({src['runs']} runs per cluster, translations: "
        f"{src.get('translations', 'true')}). Command: `.venv/bin/python benchmarks/profiles/pairwise_vote.py "
        f"{source}` (method in its docstring; "
        f"agreement {AGREE_DEG:g} degrees).",
        "",
        "Median rotation error (degrees) of the runs, the medoid run, the voted cameras and the best run; the share "
        "of view pairs within 15 degrees of the true relative rotation, voted and for the median run.",
        "",
        "| world | cluster | runs' median | medoid | voted | best | pairs ok, voted | pairs ok, a run |",
        "| --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for r in rows:
        lines.append(
            f"| {r['seed']} | {r['instance']} {r['family']} ({r['texture']}) | {r['runs_median_deg']:.0f} | "
            f"{r['medoid_deg']:.0f} | {r['voted_deg']:.0f} | {r['best_deg']:.0f} | {r['pairs_within_15_voted']:.2f} | "
            f"{r['pairs_within_15_run_median']:.2f} |"
        )
    lines += ["", *summary_bullets(summary)]
    Path(f"benchmarks/profiles/pairwise-vote{suffix}.md").write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    main(*sys.argv[1:])
