"""Do independent silhouette anneals agree where they are right? The consensus of many runs (issue 16)

``photo_pick.py`` finds that of 16 silhouette anneals per cluster the best lies a median 14-16 degrees from the
truth while the silhouettes, the colours and the hull's symmetry all fail to pick it. A different question:
if each run lands a random 50-70 degrees from the truth *in its own direction*, the runs lie farther from
each other than from the truth, and the truth sits at the centre of their cloud. Then two choosers need no
score at all: the **medoid** (the run with the lowest median rotation distance to the other runs, each pair
aligned by one global rotation, :func:`miner_core.metrics.cameras.rotation_errors`) and the **consensus**
(every run aligned to the medoid by its best global rotation, each view's rotations averaged, the chordal L2
mean: the SVD projection of their sum, iterated three times, then the grid ascent of ``silhouette_search.py``).
If instead the runs gather around a few wrong sets (systematic ambiguities), the medoid finds one of those.

Per cluster :data:`RUNS` anneals of ``coherence_anneal.py`` (each from its own random level start, the true
translations, then the grid ascent). With ``TRANSLATIONS=silhouette`` none of the truth but its up direction
is used: each view's translation starts from its silhouette (:func:`silhouette_translations`) and the anneal
moves it too (``depth_step``); the consensus takes each view's median translation over the runs.
``silhouette-centre`` and ``silhouette-depth`` take half of each, fixed, and ``silhouette-focal[-searched]``
reads the depth with each view's focal (:func:`given_translations`).
Every true cluster of the ladder-configured worlds at 96 px, the world's
masks: 601 and 602 (where the anneals were studied) and 701 and 702 (held out). Nothing is tuned.
Writes ``benchmarks/profiles/consensus-anneal[-silhouette].md`` and ``.json`` (with every run's rotations and
translations, which ``pairwise_vote.py`` reads).
Run: ``RUNS=8 TRANSLATIONS=true OMP_NUM_THREADS=1 .venv/bin/python benchmarks/profiles/consensus_anneal.py``.
"""

import json
import multiprocessing as mp
import os
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from coherence_anneal import anneal, true_clusters
from pairwise_vote import project_so3
from photo_pick import spearman
from silhouette_search import grid_ascent, random_start, rotation_error

from miner_core.bench.common import machine_info, summary_bullets
from miner_core.geometry.cameras import Camera, intrinsics
from miner_core.metrics.cameras import rotation_errors
from miner_core.recon.coherence import SilhouetteCoherence, carving_tolerance_px

SEEDS = tuple(int(s) for s in sys.argv[1:]) or (601, 602, 701, 702)
SIZE = 96
RUNS = int(os.environ.get("RUNS", "12"))
#: "true": the truth's translations (as ``coherence_anneal.py``); "silhouette": none of the truth's (see
#: :func:`silhouette_translations`), and the anneal searches each view's depth too.
TRANSLATIONS = os.environ.get("TRANSLATIONS", "true")
DEPTH_STEP = 0.1
SUFFIX = "" if TRANSLATIONS == "true" else f"-{TRANSLATIONS}"


def silhouette_translations(
    cams: list[Camera], masks: list[np.ndarray], z: float = 5.0, focal: bool = False
) -> list[Camera]:
    """``cams`` with translations read from the silhouettes alone: the object's centre on the ray through the
    centre of each silhouette's box, at a depth inversely proportional to the box's height (the median view
    at depth ``z``; the world's scale is free). With ``focal`` the depth is proportional to each camera's
    focal over the box's height, as a pinhole images an object of one size; without it (as the profiles of
    2026-12-25 before ``silhouette-focal`` ran) every view is taken to share one focal, which the worlds'
    cameras do not (their fields of view range over 30-55 degrees)."""
    boxes = []
    for m in masks:
        ys, xs = np.nonzero(m)
        boxes.append(((xs.min() + xs.max() + 1) / 2, (ys.min() + ys.max() + 1) / 2, ys.max() - ys.min() + 1))
    if focal:
        fh = np.array([c.K[0, 0] / b[2] for c, b in zip(cams, boxes, strict=True)])
        depths = z * fh / float(np.median(fh))
    else:
        h0 = float(np.median([b[2] for b in boxes]))
        depths = np.array([z * h0 / b[2] for b in boxes])
    out = []
    for c, (u, v, _), d in zip(cams, boxes, depths, strict=True):
        ray = np.linalg.solve(c.K, [u, v, 1.0])
        out.append(Camera(R=c.R, t=ray / ray[2] * d, K=c.K, width=c.width, height=c.height))
    return out


def given_translations(truth: list[Camera], masks: list[np.ndarray]) -> tuple[list[Camera], float]:
    """The anneal's cameras before it (``truth``'s rotations, which the anneal replaces) and its ``depth_step``
    for :data:`TRANSLATIONS`: ``true`` (the truth's, fixed), ``silhouette`` (:func:`silhouette_translations`,
    searched), and the two halves of the latter, each fixed: ``silhouette-centre`` (the object's centre on the
    silhouette box centre's ray, at the truth's depth) and ``silhouette-depth`` (on the truth's ray, at the
    silhouette's depth, scaled to the truth's median depth); ``silhouette-focal`` (fixed) and
    ``silhouette-focal-searched``: the depth from each camera's focal over the box's height;
    ``silhouette-one-focal`` (fixed): every view given the truth's median focal (what a source of none per view
    has), the depth from it over the box's height; ``silhouette-paper-focal``: the same at the pipeline's
    default focal, the image size (none of the truth's intrinsics)."""
    if TRANSLATIONS == "true":
        return truth, 0.0
    if TRANSLATIONS in ("silhouette-one-focal", "silhouette-paper-focal"):  # one focal for all, as without EXIF
        f = (float(np.median([g.K[0, 0] for g in truth])) if TRANSLATIONS == "silhouette-one-focal"
             else float(max(truth[0].width, truth[0].height)))  # fmt: skip
        one = [Camera(R=g.R, t=g.t, K=intrinsics(f, g.width, g.height), width=g.width, height=g.height)
               for g in truth]  # fmt: skip
        return silhouette_translations(one, masks, focal=True), 0.0
    if TRANSLATIONS in ("silhouette-focal", "silhouette-focal-searched"):
        return silhouette_translations(truth, masks, focal=True), DEPTH_STEP if "searched" in TRANSLATIONS else 0.0
    if TRANSLATIONS not in ("silhouette", "silhouette-centre", "silhouette-depth"):
        raise ValueError(
            f"TRANSLATIONS={TRANSLATIONS!r}: true, silhouette, silhouette-centre, silhouette-depth, "
            "silhouette-focal, silhouette-focal-searched, silhouette-one-focal or silhouette-paper-focal"
        )
    sil = silhouette_translations(truth, masks)
    if TRANSLATIONS == "silhouette":
        return sil, DEPTH_STEP
    scale = float(np.median([g.t[2] for g in truth]) / np.median([c.t[2] for c in sil]))
    out = []
    for c, g in zip(sil, truth, strict=True):
        ray, z = (c.t, g.t[2]) if TRANSLATIONS == "silhouette-centre" else (g.t, scale * c.t[2])
        out.append(Camera(R=g.R, t=ray / ray[2] * z, K=g.K, width=g.width, height=g.height))
    return out, 0.0


F = np.diag([-1.0, 1.0, 1.0])


def distance(a: np.ndarray, b: np.ndarray) -> float:
    """Median rotation distance (degrees) between two sets of view rotations (V, 3, 3), one global rotation aligned,
    or the mirror image of ``a`` (``F a F``: the same silhouettes of a mirrored shape) where that is nearer."""
    return float(rotation_errors(a, b, allow_reflection=True, robust=True).median_deg)


def consensus(runs: list[np.ndarray], ref: np.ndarray, rounds: int = 3) -> np.ndarray:
    """The chordal mean of ``runs`` (each (V, 3, 3) world-to-camera rotations), each aligned to the running mean
    by its best global rotation ``G`` (``R_run @ G`` against the mean; the run's mirror image ``F R F`` where it
    aligns closer), starting from ``ref``."""
    mean = ref
    for _ in range(rounds):
        acc = np.zeros_like(mean)
        for r in runs:
            fits = []
            for x in (r, F @ r @ F):  # the run or its mirror image, whichever aligns closer
                g = project_so3(np.einsum("vji,vjk->ik", x, mean))  # argmin_G sum |R_v G - M_v|
                fits.append((float(np.linalg.norm(x @ g - mean)), x @ g))
            acc += min(fits, key=lambda f: f[0])[1]
        mean = np.stack([project_so3(m) for m in acc])
    return mean


def with_rotations(cams: list[Camera], Rs: np.ndarray) -> list[Camera]:
    return [Camera(R=R, t=c.t, K=c.K, width=c.width, height=c.height) for c, R in zip(cams, Rs, strict=True)]


def world_rows(seed: int) -> list[dict[str, Any]]:
    torch.set_num_threads(1)
    rows = []
    for inst, truth, masks in true_clusters(seed, SIZE):
        t0 = time.perf_counter()
        tol = carving_tolerance_px(masks, 0.03)
        found = []
        given, depth = given_translations(truth, masks)
        for k in range(RUNS):
            rng = np.random.default_rng([seed, inst.id, k])
            start = random_start(given, rng)  # the truth's up direction, none of its rotations
            found.append(grid_ascent(masks, anneal(masks, start, tol, rng, depth_step=depth), tol))
        Rs = [np.stack([c.R for c in f]) for f in found]
        errors = [rotation_error(f, truth) for f in found]
        D = np.array([[distance(a, b) if i != j else 0.0 for j, b in enumerate(Rs)] for i, a in enumerate(Rs)])
        spread = [float(np.median(np.delete(D[i], i))) for i in range(RUNS)]
        m = int(np.argmin(spread))
        base = [  # each view's translation: the runs' median (the truth's, with the true translations)
            Camera(R=c.R, t=np.median([f[v].t for f in found], axis=0), K=c.K, width=c.width, height=c.height)
            for v, c in enumerate(truth)
        ]
        mean = with_rotations(base, consensus(Rs, Rs[m]))
        polished = grid_ascent(masks, mean, tol)
        coh = [SilhouetteCoherence(masks, f, tolerance_px=tol).score() for f in found]
        row = {
            "seed": seed,
            "instance": inst.id,
            "family": inst.family,
            "texture": inst.texture_mode,
            "runs_deg": errors,
            "runs_mirror_deg": [_mirror_error(f, truth) for f in found],
            "runs_median_deg": float(np.median(errors)),
            "best_deg": min(errors),
            "coherent_pick_deg": errors[int(np.argmax(coh))],
            "medoid_deg": errors[m],
            "consensus_deg": rotation_error(mean, truth),
            "consensus_polished_deg": rotation_error(polished, truth),
            "pair_distance_median_deg": round(float(np.median(D[np.triu_indices(RUNS, 1)])), 1),
            "error_spread_rank_corr": round(float(spearman(errors, spread)), 3),
            "seconds": round(time.perf_counter() - t0, 1),
        }
        print(row, flush=True)
        row["runs_R"] = [np.round(r, 6).tolist() for r in Rs]  # for the analyses of pairwise_vote.py
        row["truth_R"] = np.round(np.stack([c.R for c in truth]), 6).tolist()
        row["runs_t"] = [np.round(np.stack([c.t for c in f]), 6).tolist() for f in found]
        rows.append(row)
    return rows


def _mirror_error(cams: list[Camera], truth: list[Camera]) -> float:
    """The rotation error where the mirror image of ``cams`` may be the one aligned (a symmetric object's twin)."""
    R = np.stack([c.R for c in cams])
    return round(float(rotation_errors(R, np.stack([c.R for c in truth]), robust=True).median_deg), 1)


KEYS = ("runs_median_deg", "coherent_pick_deg", "medoid_deg", "consensus_deg", "consensus_polished_deg", "best_deg")


def main() -> None:
    t0 = time.perf_counter()
    with mp.get_context("spawn").Pool(2) as pool:
        rows = [r for rs in pool.map(world_rows, SEEDS) for r in rs]
    summary = {}
    for name, seeds in (("studied (601, 602)", (601, 602)), ("held out (701, 702)", (701, 702))):
        rs = [r for r in rows if r["seed"] in seeds]
        if rs:
            summary[name] = (
                {"clusters": len(rs)}
                | {k: float(np.median([r[k] for r in rs])) for k in KEYS}
                | {
                    "medoid_within_20": sum(r["medoid_deg"] <= 20 for r in rs),
                    "rank_corr_median": float(np.median([r["error_spread_rank_corr"] for r in rs])),
                }
            )
    info = machine_info()
    out = {"machine": info, "runs": RUNS, "translations": TRANSLATIONS, "summary": summary,
           "wall_seconds": round(time.perf_counter() - t0, 1), "rows": rows}  # fmt: skip
    Path(f"benchmarks/profiles/consensus-anneal{SUFFIX}.json").write_text(json.dumps(out, indent=1))
    lines = [
        "# The consensus of independent silhouette anneals (issue 16)",
        "",
        f"{time.strftime('%Y-%m-%d')} on {info['cpu']} ({info['cpus']} CPUs), torch {info['torch']}, two processes. "
        f"Command: `RUNS={RUNS} TRANSLATIONS={TRANSLATIONS} OMP_NUM_THREADS=1 .venv/bin/python "
        f"benchmarks/profiles/consensus_anneal.py` (method in its docstring; {RUNS} anneals per cluster, "
        f"translations: {TRANSLATIONS}; {out['wall_seconds'] / 60:.0f} minutes).",
        "",
        "Median rotation error (degrees) of: the runs (a random choice), the most coherent run, the medoid run, the "
        "consensus (and after the grid ascent), the best run (an oracle); the runs' median pairwise distance; the "
        "rank correlation of a run's error with its median distance to the others.",
        "",
        "| world | cluster | runs' median | most coherent | medoid | consensus | polished | best | pairs | rank corr |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for r in rows:
        lines.append(
            f"| {r['seed']} | {r['instance']} {r['family']} ({r['texture']}) | {r['runs_median_deg']:.0f} | "
            f"{r['coherent_pick_deg']:.0f} | {r['medoid_deg']:.0f} | {r['consensus_deg']:.0f} | "
            f"{r['consensus_polished_deg']:.0f} | {r['best_deg']:.0f} | {r['pair_distance_median_deg']:.0f} | "
            f"{r['error_spread_rank_corr']:.2f} |"
        )
    lines += ["", *summary_bullets(summary)]
    Path(f"benchmarks/profiles/consensus-anneal{SUFFIX}.md").write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
