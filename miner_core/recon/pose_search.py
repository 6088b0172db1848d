"""Pose search for a cluster with keypoint-initialised level cameras: which depth-reversal twin, which
keypoint hypothesis per view, alternated with bundle adjustment.

Beyond the paper. The keypoints leave two kinds of ambiguity that the silhouettes settle:

1. **Depth reversal.** The factorization's two twins (:func:`~miner_core.geometry.upright.upright_twins`)
   give level cameras looking at the object from above and from below; their keypoint costs often differ
   by little (the geometry bench's stool: 76.4 against 78.4 px^2, the cheaper twin the wrong one). Each
   twin's poses are selected by silhouette coherence (:func:`~miner_core.recon.coherence.select_poses`)
   and the twin with the higher coherence is kept.
2. **Each view's pose among its keypoint hypotheses.** The bundle adjustment runs from the kept twin's
   keypoint cameras and from its selected cameras, and the two race: at ``cfg.race_fraction`` of the run
   only the lower training loss goes on (:func:`~miner_core.recon.candidates.reconstruct_best`).

Then it alternates: the coherence selection runs again from the bundle-adjusted cameras (the same
hypotheses, but the other views are now refined, so a wrong view stands out more sharply), and when it
changes a view the bundle adjustment runs from the new cameras: with ``cfg.reselect_from = 0`` (the
default) from a new field, going on past the race point only when its training loss there is below the kept
run's at the same point; with ``reselect_from > 0`` from the kept run's field, for the schedule after that
fraction of it (:func:`~miner_core.recon.candidates.warm_start`; measured and left off by default:
``benchmarks/profiles/reselect-warm.md``). It is kept when its converged
loss is lower. This repeats at most ``rounds`` times and stops when the selection changes nothing or the loss
does not drop.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from miner_core.geometry.init import PerspectiveInit
from miner_core.recon.candidates import BestReconstruction, keep_lower, reconstruct_best, warm_start
from miner_core.recon.coherence import PoseSelection, select_poses
from miner_core.recon.optimize import ReconConfig

F64 = NDArray[np.float64]


@dataclass(frozen=True)
class SearchRound:
    """One alternation: the selection from the bundle-adjusted cameras and, when it changed a view, the
    converged loss of the bundle adjustment from its cameras (None when the race stopped it) and whether
    that run was kept."""

    selection: PoseSelection
    loss: float | None
    kept: bool


@dataclass(frozen=True)
class PoseSearch:
    """Result of :func:`search_poses`.

    Attributes:
        best: the kept reconstruction over every run (candidates ``keypoints``, ``silhouette`` and
            ``reselected``, ``reselected_2``, ... for the alternations that ran).
        init: the kept twin's keypoint cameras and points.
        selection: the kept twin's first selection.
        coherence: each twin's coherence after its selection, ``{"direct": ..., "reversed": ...}``.
        rounds: the alternations, in order.
        seconds: wall time.
    """

    best: BestReconstruction
    init: PerspectiveInit
    selection: PoseSelection
    coherence: dict[str, float]
    rounds: list[SearchRound]
    seconds: float


def search_poses(
    masks: Sequence[NDArray[np.bool_]],
    twins: Sequence[PerspectiveInit],
    W: F64,
    inliers: NDArray[np.bool_],
    cfg: ReconConfig,
    names: Sequence[str] | None = None,
    progress: Callable[[int, int, float], None] | None = None,
    rounds: int = 1,
) -> PoseSearch:
    """Search the cluster's poses and reconstruct it (see the module docstring).

    Args:
        masks: (H, W) silhouettes, one per camera.
        twins: the level cameras of each depth-reversal twin (``upright_twins``' inits), in any order.
        W: (2F, P) keypoints in pixels; ``inliers`` (F, P) the entries the factorization kept.
        cfg: bundle-adjustment settings.
        names: image names for error messages.
        progress: ``progress(step, total, loss)`` over every bundle adjustment; ``total`` counts the runs
            that may happen and the last call has ``step == total``.
        rounds: alternations of selection and bundle adjustment after the first.
    """
    if not twins:
        raise ValueError("no camera twins")
    t0 = time.perf_counter()
    selections = [select_poses(masks, tw, W, inliers, misses=cfg.coherence_misses) for tw in twins]
    k = int(np.argmax([s.coherence_after for s in selections]))  # the first of equal scores
    init, selection = twins[k], selections[k]
    coherence = {
        ("reversed" if tw.reflected else "direct"): s.coherence_after for tw, s in zip(twins, selections, strict=True)
    }
    total = (2 + rounds) * cfg.iters
    done = 0
    last = float("nan")

    def report(step: int, _n: int, loss: float) -> None:
        nonlocal last
        last = loss
        if progress is not None:
            progress(min(done + step, total), total, loss)

    best = reconstruct_best(
        masks, {"keypoints": init.cameras, "silhouette": selection.cameras}, cfg, names=names, progress=report
    )
    done = 2 * cfg.iters
    history: list[SearchRound] = []
    for r in range(rounds):
        again = select_poses(masks, init, W, inliers, start=best.result.cameras, misses=cfg.coherence_misses)
        if not again.changed:
            history.append(SearchRound(again, None, False))
            break
        name = "reselected" if r == 0 else f"reselected_{r + 1}"
        if cfg.reselect_from > 0:  # the new cameras go on from the kept field, for the rest of the schedule
            run = warm_start(masks, name, again.cameras, best.result, cfg, names=names, progress=report)
        else:  # a new field, racing the kept run's score at the race point: it goes on only when below it
            run = reconstruct_best(
                masks, {name: again.cameras}, cfg, names=names, progress=report, bar=best.race[best.chosen]
            )
        done += cfg.iters
        loss = run.losses.get(name)
        kept = loss is not None and loss < best.losses[best.chosen]
        best = keep_lower(best, run)
        history.append(SearchRound(again, loss, kept))
        if not kept:
            break
    if progress is not None:
        progress(total, total, last)
    return PoseSearch(best, init, selection, coherence, history, time.perf_counter() - t0)


def pose_search_report(found: PoseSearch, names: Sequence[str]) -> dict[str, Any]:
    """The report's record of a search (JSON-ready): the twin kept and each twin's coherence, the first
    selection, every alternation, the run kept, the converged loss of every run that went to the end, and
    every run's race score and steps taken."""
    sel = found.selection
    return {
        "twin": "reversed" if found.init.reflected else "direct",
        "twin_coherence": found.coherence,
        "views_changed": [names[k] for k in sel.changed],
        "coherence_before": sel.coherence_before,
        "coherence_after": sel.coherence_after,
        "hypotheses": sel.hypotheses,
        "rounds": [
            {
                "views_changed": [names[k] for k in r.selection.changed],
                "coherence_before": r.selection.coherence_before,
                "coherence_after": r.selection.coherence_after,
                "converged_loss": r.loss,
                "kept": r.kept,
            }
            for r in found.rounds
        ],
        "chosen": found.best.chosen,
        "converged_loss": found.best.losses,
        "race_score": found.best.race,
        "steps": found.best.steps,
        "seconds": found.seconds,
    }
