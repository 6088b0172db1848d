"""Bundle adjustment from several sets of initial cameras, keeping the one that explains the silhouettes
best.

Beyond the paper. When the keypoints leave a view's pose ambiguous (:mod:`miner_core.recon.coherence`),
the reconstruction runs from each candidate set of cameras and keeps the lowest converged loss: the mean
BCE over every pixel between the field's silhouettes and the masks
(:func:`~miner_core.recon.score.silhouette_bce`), the figure the paper filters shapes by. Candidates that
are the same cameras run once.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from miner_core.cameras import Camera
from miner_core.recon.optimize import ReconConfig, ReconResult, reconstruct
from miner_core.recon.score import silhouette_bce


@dataclass(frozen=True)
class BestReconstruction:
    """The kept reconstruction.

    Attributes:
        result: its bundle-adjusted field and cameras.
        chosen: the name of the candidate it started from.
        start_cameras: that candidate's initial cameras.
        losses: converged loss of every candidate, by name (a duplicate shares its twin's).
        image_losses: (F,) the kept reconstruction's converged loss per image (``losses[chosen]`` is their mean).
        runs: every candidate's reconstruction, by name (a duplicate shares its twin's).
        seconds: wall time of all runs.
    """

    result: ReconResult
    chosen: str
    start_cameras: list[Camera]
    losses: dict[str, float]
    image_losses: NDArray[np.float64]
    runs: dict[str, ReconResult]
    seconds: float


def _same(a: Sequence[Camera], b: Sequence[Camera]) -> bool:
    return all(x is y for x, y in zip(a, b, strict=True))


def reconstruct_best(
    masks: Sequence[NDArray[np.bool_]],
    candidates: Mapping[str, Sequence[Camera]],
    cfg: ReconConfig,
    names: Sequence[str] | None = None,
    progress: Callable[[int, int, float], None] | None = None,
) -> BestReconstruction:
    """Run :func:`~miner_core.recon.optimize.reconstruct` from each candidate (name -> one camera per mask)
    and keep the lowest converged loss; ties keep the earlier candidate. ``progress`` sees the runs one
    after another as ``progress(step, runs * iters, loss)``."""
    if not candidates:
        raise ValueError("no candidate cameras")
    runs: list[tuple[str, list[Camera]]] = []
    alias: dict[str, str] = {}
    for name, cams in candidates.items():
        twin = next((n for n, c in runs if _same(c, cams)), None)
        if twin is None:
            runs.append((name, list(cams)))
        else:
            alias[name] = twin
    results: dict[str, tuple[ReconResult, NDArray[np.float64]]] = {}
    for r, (name, cams) in enumerate(runs):

        def step(i: int, n: int, loss: float, r: int = r) -> None:
            if progress is not None:
                progress(r * n + i, len(runs) * n, loss)

        res = reconstruct(masks, cams, cfg, names=names, progress=step if progress else None)
        results[name] = (res, silhouette_bce(res.field, masks, res.cameras))
    losses = {name: float(results[alias.get(name, name)][1].mean()) for name in candidates}
    best = min(results, key=lambda n: losses[n])  # the first of equal losses
    return BestReconstruction(
        result=results[best][0],
        chosen=best,
        start_cameras=next(c for n, c in runs if n == best),
        losses=losses,
        image_losses=results[best][1],
        runs={name: results[alias.get(name, name)][0] for name in candidates},
        seconds=sum(res.seconds for res, _ in results.values()),
    )


def keep_lower(a: BestReconstruction, b: BestReconstruction) -> BestReconstruction:
    """Two sets of runs as one: every candidate's loss and run, the kept one the lower loss of the two
    kept ones (``a``'s on a tie). Candidate names must differ."""
    if set(a.losses) & set(b.losses):
        raise ValueError(f"candidate names repeat: {sorted(set(a.losses) & set(b.losses))}")
    win = b if b.losses[b.chosen] < a.losses[a.chosen] else a
    return BestReconstruction(
        result=win.result,
        chosen=win.chosen,
        start_cameras=win.start_cameras,
        losses={**a.losses, **b.losses},
        image_losses=win.image_losses,
        runs={**a.runs, **b.runs},
        seconds=a.seconds + b.seconds,
    )
