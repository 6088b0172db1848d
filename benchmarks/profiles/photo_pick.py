"""Can the colours, or the hull's symmetry, choose among camera sets that the silhouettes cannot tell apart? (issue 16)

``photo_anneal.py`` finds that a search driven by photo-consistency is gamed: on the loose hull of wrong
cameras a few agreeing voxels score better than the truth. Here the search stays on the silhouettes and the
colours only choose. Per cluster, :data:`RUNS` independent silhouette anneals (``coherence_anneal.py``'s, each
from its own random level start with the true translations, then its grid ascent) give camera sets that all
explain the silhouettes about as well as the truth; among those within :data:`COHERENCE_MARGIN` of the most
coherent, the pick is the one whose hull has the lowest chromaticity deviation (``photo_consistency.py``'s
score at 48^3); a second pick, among the same, is the one whose visual hull (96^3) is the most mirror-symmetric
about a vertical plane (:func:`miner_core.recon.symmetry.mirror_asymmetry`; every family of the world is
symmetric). Their median rotation errors are set against the median over the runs (what a random choice
gives) and the most coherent run's (the silhouettes' choice).

Clusters: the per-instance (one texture in every view) true clusters of the ladder-configured worlds at 96 px:
601 and 602 (where the score was found) and 701 and 702 (held out). Nothing is tuned: :data:`RUNS` and the
margin were set before the run. Writes ``benchmarks/profiles/photo-pick.md`` and ``.json``.
Run: ``OMP_NUM_THREADS=1 .venv/bin/python benchmarks/profiles/photo_pick.py``.
"""

import json
import multiprocessing as mp
import time
from pathlib import Path
from typing import Any

import numpy as np
import photo_consistency as pc
import torch
from coherence_anneal import anneal
from silhouette_search import grid_ascent, random_start, rotation_error

from miner_core.bench.common import machine_info, summary_bullets
from miner_core.evaluation.oracle import visual_hull
from miner_core.geometry.cameras import Camera
from miner_core.recon.coherence import SilhouetteCoherence
from miner_core.recon.symmetry import cameras_up, mirror_asymmetry

SEEDS = (601, 602, 701, 702)
RUNS = 16
COHERENCE_MARGIN = 0.01


def world_rows(seed: int) -> list[dict[str, Any]]:
    torch.set_num_threads(1)
    rows = []
    for inst, truth, masks, images, tol in pc.per_instance_clusters(seed):
        t0 = time.perf_counter()
        runs = []
        for k in range(RUNS):
            rng = np.random.default_rng([seed, inst.id, k])
            found = grid_ascent(masks, anneal(masks, random_start(truth, rng), tol, rng), tol)
            runs.append(
                {
                    "rotation_error_deg": rotation_error(found, truth),
                    "coherence": round(SilhouetteCoherence(masks, found, tolerance_px=tol).score(), 4),
                    "dev": pc.photo_score(images, masks, found, tol)["median_dev"],
                    "asymmetry": _hull_asymmetry(masks, found),
                }
            )
        top = max(r["coherence"] for r in runs)
        near = [r for r in runs if r["coherence"] >= top - COHERENCE_MARGIN]
        row = {
            "seed": seed,
            "instance": inst.id,
            "family": inst.family,
            "truth": {
                "dev": pc.photo_score(images, masks, truth, tol)["median_dev"],
                "coherence": round(SilhouetteCoherence(masks, truth, tolerance_px=tol).score(), 4),
            },
            "median_deg": float(np.median([r["rotation_error_deg"] for r in runs])),
            "best_deg": min(r["rotation_error_deg"] for r in runs),
            "coherent_pick_deg": max(runs, key=lambda r: r["coherence"])["rotation_error_deg"],
            "photo_pick_deg": min(near, key=lambda r: r["dev"])["rotation_error_deg"],
            "symmetry_pick_deg": min(near, key=lambda r: r["asymmetry"])["rotation_error_deg"],
            "candidates": len(near),
            "rank_corr_dev_error": round(
                float(spearman([r["dev"] for r in runs], [r["rotation_error_deg"] for r in runs])), 3
            ),
            "runs": runs,
            "seconds": round(time.perf_counter() - t0, 1),
        }
        print({k: v for k, v in row.items() if k != "runs"}, flush=True)
        rows.append(row)
    return rows


def _hull_asymmetry(masks: list[np.ndarray], cams: list[Camera]) -> float:
    """The mirror asymmetry of the visual hull of ``masks`` under ``cams`` about its best vertical plane."""
    hull = visual_hull(masks, cams).to_mesh()
    return round(float(mirror_asymmetry(hull, cameras_up(np.stack([c.R for c in cams]))).asymmetry), 5)


def spearman(a: list[float], b: list[float]) -> float:
    ra, rb = np.argsort(np.argsort(a)), np.argsort(np.argsort(b))
    return float(np.corrcoef(ra, rb)[0, 1])


def main() -> None:
    t0 = time.perf_counter()
    with mp.get_context("spawn").Pool(2) as pool:
        rows = [r for rs in pool.map(world_rows, SEEDS) for r in rs]
    keys = ["median_deg", "coherent_pick_deg", "photo_pick_deg", "symmetry_pick_deg", "best_deg"]
    summary = {}
    for name, seeds in (("found on (601, 602)", (601, 602)), ("held out (701, 702)", (701, 702))):
        rs = [r for r in rows if r["seed"] in seeds]
        summary[name] = (
            {"clusters": len(rs)}
            | {k: float(np.median([r[k] for r in rs])) for k in keys}
            | {
                "photo_pick_within_15": sum(r["photo_pick_deg"] <= 15 for r in rs),
                "rank_corr_median": float(np.median([r["rank_corr_dev_error"] for r in rs])),
            }
        )
    info = machine_info()
    out = {
        "machine": info,
        "runs": RUNS,
        "margin": COHERENCE_MARGIN,
        "summary": summary,
        "wall_seconds": round(time.perf_counter() - t0, 1),
        "rows": rows,
    }
    Path("benchmarks/profiles/photo-pick.json").write_text(json.dumps(out, indent=1))
    lines = [
        "# Choosing among silhouette-consistent camera sets by photo-consistency (issue 16)",
        "",
        f"{time.strftime('%Y-%m-%d')} on {info['cpu']} ({info['cpus']} CPUs), torch {info['torch']}, two processes. "
        "Command: `OMP_NUM_THREADS=1 .venv/bin/python benchmarks/profiles/photo_pick.py` (method in its docstring; "
        f"{RUNS} anneals per cluster, margin {COHERENCE_MARGIN}; {out['wall_seconds'] / 60:.0f} minutes).",
        "",
        "Median rotation error (degrees) of: the runs (a random choice), the most coherent run, the photo pick, "
        "the symmetry pick, and the best run (an oracle); the rank correlation of the runs' deviation with their "
        "error.",
        "",
        "| world | cluster | runs' median | most coherent | photo pick (of n) | symmetry pick | best | rank corr |",
        "| --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for r in rows:
        lines.append(
            f"| {r['seed']} | {r['instance']} {r['family']} | {r['median_deg']:.0f} | {r['coherent_pick_deg']:.0f} | "
            f"{r['photo_pick_deg']:.0f} ({r['candidates']}) | {r['symmetry_pick_deg']:.0f} | {r['best_deg']:.0f} | "
            f"{r['rank_corr_dev_error']:.2f} |"
        )
    lines += ["", *summary_bullets(summary)]
    Path("benchmarks/profiles/photo-pick.md").write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
