"""Do the silhouettes single out the true cameras? Annealing the coherence with the true translations (issue 16)

``silhouette_search.py`` (the sibling profile) finds that neither the pose search's selection nor a steepest
ascent from random starts reaches the true cameras' silhouette coherence. That search keeps the keypoint
start's translations, so it cannot tell a weak search from an objective that does not single out the truth.
Here the translations are the TRUE ones (the object's centre at its true pixel and depth in every view) and
only the rotations are searched: from a random level pose per view (about the true up direction),
simulated annealing of the coherence (:class:`~miner_core.recon.coherence.SilhouetteCoherence` at 32^3;
:data:`STEPS` proposals, each one view's viewing direction turned by a normal step of 15 degrees, or with
probability 0.2 drawn anew; Metropolis acceptance at a temperature falling geometrically from 0.02 to 5e-4;
the best set seen kept), then the steepest ascent over 200 grid poses per view of ``silhouette_search.py``.
The result and the truth are scored by the coherence at 48^3 and by the median rotation error. Two carving
tolerances: the pose search's (3 % of the silhouettes' size: 2-3 px here) and 1 px. If the search reaches the
truth's coherence with cameras far from the truth, the silhouettes do not single out the cameras, whatever
the search. Worlds 601 and 602 at 96 px (the ladder's configuration, not its seeds), the true clusters, the
world's masks; one torch thread, the two worlds in two processes. Nothing is chosen here.
Writes ``benchmarks/profiles/coherence-anneal.md`` and ``.json``.
Run: ``OMP_NUM_THREADS=1 .venv/bin/python benchmarks/profiles/coherence_anneal.py``.
"""

import json
import multiprocessing as mp
import tempfile
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import torch
from silhouette_search import SEARCH_RESOLUTION, grid_ascent, random_start, rotation_error

from miner_core.bench.common import machine_info
from miner_core.bench.ladder import ladder_world
from miner_core.geometry.cameras import Camera
from miner_core.geometry.upright import estimate_up, upright_rotation
from miner_core.io.images import read_mask
from miner_core.recon.coherence import SilhouetteCoherence, carving_tolerance_px

SEEDS = (601, 602)
SIZE = 96
STEPS = 6000
TEMPERATURE = (0.02, 5e-4)


def turned(d: np.ndarray, u: np.ndarray, sigma_deg: float, rng: np.random.Generator) -> np.ndarray:
    """``d`` turned by a normal step of ``sigma_deg`` (a new direction for a large step), away from the poles."""
    while True:
        v = d + rng.normal(size=3) * np.radians(sigma_deg)
        v /= np.linalg.norm(v)
        if abs(v @ u) < 0.97:
            return v


def anneal(
    masks: list[np.ndarray],
    start: list[Camera],
    tol: int,
    rng: np.random.Generator,
    penalty: Callable[[list[Camera]], float] | None = None,
    steps: int = STEPS,
    depth_step: float = 0.0,
) -> list[Camera]:
    """The annealing of the module docstring from ``start`` (translations kept); the best set seen. With
    ``penalty``, the objective is the coherence minus ``penalty(cameras)`` (``photo_anneal.py``). With
    ``depth_step``, three proposals in ten instead move one view's translation: its x and y by a normal step of
    ``depth_step / 4`` of its depth (the object's centre to another pixel), then all of it scaled by
    ``exp(N(0, depth_step))`` (the centre along its ray): ``consensus_anneal.py`` without the truth's."""
    u = estimate_up(np.stack([c.R for c in start]))
    coh = SilhouetteCoherence(masks, start, resolution=SEARCH_RESOLUTION, tolerance_px=tol)
    dirs = [c.R[2].copy() for c in start]

    def objective(coherence: float, cams: list[Camera]) -> float:
        return coherence - (penalty(cams) if penalty is not None else 0.0)

    score = objective(coh.score(), list(coh.cameras))
    best = (score, list(coh.cameras))
    for i in range(steps):
        T = TEMPERATURE[0] * (TEMPERATURE[1] / TEMPERATURE[0]) ** (i / steps)
        k = int(rng.integers(len(start)))
        c = coh.cameras[k]
        if depth_step and rng.random() < 0.3:
            d = dirs[k]
            shift = np.array([*(rng.normal(size=2) * depth_step / 4 * c.t[2]), 0.0])  # the centre's pixel
            t = (c.t + shift) * np.exp(rng.normal() * depth_step)
            cam = Camera(R=c.R, t=t, K=c.K, width=c.width, height=c.height)
        else:
            d = turned(rng.normal(size=3), u, 180.0, rng) if rng.random() < 0.2 else turned(dirs[k], u, 15.0, rng)
            cam = Camera(R=upright_rotation(d, u), t=c.t, K=c.K, width=c.width, height=c.height)
        s, view = coh.trial(k, cam)
        if penalty is not None:
            s = objective(s, [cam if j == k else x for j, x in enumerate(coh.cameras)])
        if s >= score or rng.random() < np.exp((s - score) / T):
            coh.set_camera(k, cam, view)
            dirs[k], score = d, s
            if s > best[0]:
                best = (s, list(coh.cameras))
    return best[1]


def true_clusters(seed: int, size: int) -> Iterator[tuple[Any, list[Camera], list[np.ndarray]]]:
    """Each true cluster of the ladder-configured world ``seed`` at ``size`` px: its instance, true cameras and
    the world's masks (the world lives in a temporary folder while the generator runs)."""
    with tempfile.TemporaryDirectory() as tmp_name:
        scene = ladder_world(Path(tmp_name) / "w", seed, size)
        for inst in scene.truth.instances:
            ims = scene.images_of(inst.id)
            truth = [scene.camera(i) for i in ims]
            yield inst, truth, [read_mask(scene.root / "masks" / f"{Path(i.file).stem}.png") for i in ims]


def world_rows(seed: int) -> list[dict[str, Any]]:
    torch.set_num_threads(1)
    rng = np.random.default_rng(0)
    rows = []
    for inst, truth, masks in true_clusters(seed, SIZE):
        t0 = time.perf_counter()
        row: dict[str, Any] = {"seed": seed, "instance": inst.id, "family": inst.family, "views": len(truth)}
        for name, tol in (("tolerance 3 %", carving_tolerance_px(masks, 0.03)), ("tolerance 1 px", 1)):

            def scored(cams: list[Camera], tol: int = tol, masks: Any = masks, truth: Any = truth) -> list[float]:
                c = SilhouetteCoherence(masks, cams, tolerance_px=tol).score()
                return [round(c, 4), rotation_error(cams, truth)]

            found = grid_ascent(masks, anneal(masks, random_start(truth, rng), tol, rng), tol)
            row[name] = {"px": tol, "truth": scored(truth)[0], "found": scored(found)}
        row["seconds"] = round(time.perf_counter() - t0, 1)
        print(row, flush=True)
        rows.append(row)
    return rows


def main() -> None:
    t0 = time.perf_counter()
    with mp.get_context("spawn").Pool(len(SEEDS)) as pool:
        rows = [r for rs in pool.map(world_rows, SEEDS) for r in rs]
    summary = {}
    for name in ("tolerance 3 %", "tolerance 1 px"):
        gap = [r[name]["truth"] - r[name]["found"][0] for r in rows]
        summary[name] = {
            "found_within_0.01_of_truth_or_above": sum(g <= 0.01 for g in gap),
            "of_those_over_30_deg_off": sum(
                g <= 0.01 and r[name]["found"][1] > 30 for g, r in zip(gap, rows, strict=True)),
            "truth_minus_found_median": round(float(np.median(gap)), 4),
            "found_rotation_error_median_deg": float(np.median([r[name]["found"][1] for r in rows])),
        }  # fmt: skip
    info = machine_info()
    out = {"machine": info, "wall_seconds": round(time.perf_counter() - t0, 1), "steps": STEPS, "summary": summary,
           "rows": rows}  # fmt: skip
    Path("benchmarks/profiles/coherence-anneal.json").write_text(json.dumps(out, indent=1))
    lines = ["# Annealing the silhouette coherence with the true translations (issue 16)", "",
             f"{time.strftime('%Y-%m-%d')} on {info['cpu']} ({info['cpus']} CPUs), torch {info['torch']}, one thread "
             "per world. Command: `OMP_NUM_THREADS=1 .venv/bin/python benchmarks/profiles/coherence_anneal.py` "
             f"(method in its docstring; worlds {SEEDS[0]} and {SEEDS[1]} at {SIZE} px, {STEPS} proposals; "
             f"{out['wall_seconds'] / 60:.0f} minutes).", "",
             "Each cell: the truth's coherence; the coherence the search reached (its median rotation error, degrees).",
             "", "| world | cluster | tolerance 3 % (px) | tolerance 1 px |", "| --- | --- | --- | --- |"]  # fmt: skip
    for r in rows:
        cells = [f"{r[n]['truth']:.3f}; {r[n]['found'][0]:.3f} ({r[n]['found'][1]:.0f})" for n in
                 ("tolerance 3 %", "tolerance 1 px")]  # fmt: skip
        lines.append(f"| {r['seed']} | {r['instance']} {r['family']} | {cells[0]} ({r['tolerance 3 %']['px']} px) | "
                     f"{cells[1]} |")  # fmt: skip
    lines += [""] + [f"Summary, {k}: " + ", ".join(f"{a.replace('_', ' ')} {b}" for a, b in v.items())
                     for k, v in summary.items()]  # fmt: skip
    Path("benchmarks/profiles/coherence-anneal.md").write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
