"""Bundle adjustment from several sets of initial cameras, keeping the one that explains the silhouettes
best.

Beyond the paper. When the keypoints leave a view's pose ambiguous (:mod:`miner_core.recon.coherence`),
the reconstruction runs from each candidate set of cameras and keeps the lowest converged loss: the mean
BCE over every pixel between the field's silhouettes and the masks
(:func:`~miner_core.recon.score.silhouette_bce`), the figure the paper filters shapes by. Candidates that
are the same cameras run once. The candidates race (successive halving, one round): each runs a fraction
of the iterations (``ReconConfig.race_fraction``), and only those whose training loss over the last steps
is within ``ReconConfig.race_margin`` of the lowest go on, so that a cluster pays for about one whole run
instead of one per candidate (issue 17: the wrong start's 600 further steps were thrown away). The runs
are :class:`~miner_core.recon.optimize.BundleAdjustment` objects, so the one that goes on continues where
it stopped and ends as a whole run from its start would.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from miner_core.geometry.cameras import Camera
from miner_core.recon.optimize import BundleAdjustment, ReconConfig, ReconResult
from miner_core.recon.score import silhouette_bce


@dataclass(frozen=True)
class BestReconstruction:
    """The kept reconstruction.

    Attributes:
        result: its bundle-adjusted field and cameras.
        chosen: the name of the candidate it started from.
        start_cameras: that candidate's initial cameras.
        losses: converged loss of every candidate that ran to the end, by name (a duplicate shares its
            twin's).
        image_losses: (F,) the kept reconstruction's converged loss per image (``losses[chosen]`` is their mean).
        runs: every candidate's reconstruction, by name (a duplicate shares its twin's); a candidate stopped
            by the race has its run as it was when stopped.
        race: every candidate's race score (mean training BCE of the last :data:`RACE_WINDOW` steps before
            the race point), by name.
        steps: the steps each candidate ran, by name.
        seconds: wall time of all runs.
    """

    result: ReconResult
    chosen: str
    start_cameras: list[Camera]
    losses: dict[str, float]
    image_losses: NDArray[np.float64]
    runs: dict[str, ReconResult]
    race: dict[str, float]
    steps: dict[str, int]
    seconds: float


RACE_WINDOW = 50
"""Steps whose mean training BCE is a candidate's race score (about 50 x 1024 rays)."""


def _same(a: Sequence[Camera], b: Sequence[Camera]) -> bool:
    return all(x is y for x, y in zip(a, b, strict=True))


def race_steps(cfg: ReconConfig) -> int:
    """The race point: ``cfg.race_fraction`` of the iterations, at least :data:`RACE_WINDOW` steps."""
    return min(cfg.iters, max(round(cfg.race_fraction * cfg.iters), RACE_WINDOW))


def reconstruct_best(
    masks: Sequence[NDArray[np.bool_]],
    candidates: Mapping[str, Sequence[Camera]],
    cfg: ReconConfig,
    names: Sequence[str] | None = None,
    progress: Callable[[int, int, float], None] | None = None,
    bar: float | None = None,
) -> BestReconstruction:
    """Bundle-adjust from each candidate (name -> one camera per mask) and keep the lowest converged loss.

    A race (successive halving with one round): every candidate runs to the race point (:func:`race_steps`),
    and those whose race score is within ``cfg.race_margin`` (relative) of the lowest go on to the end,
    where the lowest converged loss is kept (ties keep the earlier candidate). With ``bar`` (the race score
    of a run already kept, see :func:`~miner_core.recon.pose_search.search_poses`) the lowest is taken over
    the bar too, so that a candidate goes on only when it races about as well as the kept run did; when
    none goes on the result has no finished run: ``chosen`` is the lowest race score and ``losses`` is
    empty. With ``cfg.race_fraction = 1`` every candidate runs to the end. ``progress`` sees every step
    taken as ``progress(step, total, loss)`` with ``total`` the steps of running every candidate to the
    end; the last call has ``step == total``."""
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
    total = len(runs) * cfg.iters
    taken = 0  # steps of every run before the current piece
    start = 0  # the step the current piece started at

    def step(i: int, _n: int, loss: float) -> None:
        if progress is not None:
            progress(taken + i - start, total, loss)

    r_end = race_steps(cfg)
    bas: dict[str, BundleAdjustment] = {}
    for name, cams in runs:
        bas[name] = ba = BundleAdjustment(masks, cams, cfg, names=names)
        start = 0
        ba.run(r_end, progress=step if progress else None)
        taken += r_end
    race = {name: bas[name].recent_loss(RACE_WINDOW) for name, _ in runs}
    low = min(race.values()) if bar is None else min(bar, *race.values())
    for ba in (bas[n] for n in bas if race[n] <= low * (1 + cfg.race_margin)):  # they go on
        start = ba.step
        ba.run(progress=step if progress else None)
        taken += ba.step - start
    results = {name: ba.result() for name, ba in bas.items()}
    finished = {name: silhouette_bce(results[name].field, masks, results[name].cameras) for name in results
                if bas[name].done}  # fmt: skip
    if finished:  # the lowest converged loss of those that ran to the end
        lead = min(finished, key=lambda n: float(finished[n].mean()))  # the first of equal losses
    else:
        lead = min(race, key=lambda n: race[n])
    losses = {
        name: float(finished[alias.get(name, name)].mean()) for name in candidates if alias.get(name, name) in finished
    }
    image_losses = finished.get(lead, np.full(len(masks), np.nan))
    if progress is not None:
        progress(total, total, float("nan") if not results[lead].losses else results[lead].losses[-1])
    return BestReconstruction(
        result=results[lead],
        chosen=lead,
        start_cameras=next(c for n, c in runs if n == lead),
        losses=losses,
        image_losses=image_losses,
        runs={name: results[alias.get(name, name)] for name in candidates},
        race={name: race[alias.get(name, name)] for name in candidates},
        steps={name: bas[alias.get(name, name)].step for name in candidates},
        seconds=sum(ba.seconds for ba in bas.values()),
    )


def warm_start(
    masks: Sequence[NDArray[np.bool_]],
    name: str,
    cameras: Sequence[Camera],
    kept: ReconResult,
    cfg: ReconConfig,
    names: Sequence[str] | None = None,
    progress: Callable[[int, int, float], None] | None = None,
) -> BestReconstruction:
    """Bundle-adjust candidate ``name`` (one camera per mask) from the field of a ``kept`` run (its cube too)
    for the rest of the schedule after ``cfg.reselect_from`` of it (:class:`BundleAdjustment`'s
    ``start_step``), as one finished run. Its race score is the mean training BCE of its first
    :data:`RACE_WINDOW` steps. ``progress(step, total, loss)`` counts its own steps."""
    start = min(round(cfg.reselect_from * cfg.iters), cfg.iters - 1)
    ba = BundleAdjustment(masks, cameras, cfg, names=names, bound=kept.bound, field=kept.field, start_step=start)
    total = cfg.iters - start

    def step(i: int, _n: int, loss: float) -> None:
        if progress is not None:
            progress(i - start, total, loss)

    ba.run(min(start + RACE_WINDOW, cfg.iters), progress=step)
    race = ba.recent_loss(RACE_WINDOW)
    ba.run(progress=step)
    result = ba.result()
    image_losses = silhouette_bce(result.field, masks, result.cameras)
    return BestReconstruction(
        result=result,
        chosen=name,
        start_cameras=list(cameras),
        losses={name: float(image_losses.mean())},
        image_losses=image_losses,
        runs={name: result},
        race={name: race},
        steps={name: ba.step - start},
        seconds=ba.seconds,
    )


def keep_lower(a: BestReconstruction, b: BestReconstruction) -> BestReconstruction:
    """Two sets of runs as one: every candidate's loss, race score and run, the kept one the lower converged
    loss of the two kept ones (``a``'s on a tie, and when ``b`` has no finished run). Candidate names must
    differ."""
    if set(a.runs) & set(b.runs):
        raise ValueError(f"candidate names repeat: {sorted(set(a.runs) & set(b.runs))}")
    if not a.losses:
        raise ValueError("the first set of runs has no finished run")
    win = b if b.losses and b.losses[b.chosen] < a.losses[a.chosen] else a
    return BestReconstruction(
        result=win.result,
        chosen=win.chosen,
        start_cameras=win.start_cameras,
        losses={**a.losses, **b.losses},
        image_losses=win.image_losses,
        runs={**a.runs, **b.runs},
        race={**a.race, **b.race},
        steps={**a.steps, **b.steps},
        seconds=a.seconds + b.seconds,
    )
