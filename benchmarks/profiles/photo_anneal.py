"""Can a search find the cameras by photo-consistency? Annealing silhouettes and colours together (issue 16)

``photo_consistency.py`` finds that where every view shows one texture, the colours of the carved hull
agree best under the true cameras: in 7 of 7 such clusters the truth's chromaticity deviation is below that
of cameras annealed on the silhouettes alone (1.3-5 x lower), which the silhouettes rate as high as the
truth. Here the search itself uses it: ``coherence_anneal.py``'s simulated annealing of the rotations (true
translations, random level starts, :data:`STEPS` proposals) maximises ``coherence - weight x deviation``,
the deviation being ``photo_consistency.photo_score`` at 32^3 (7 ms a set). A set with fewer than
:data:`MIN_COVERAGE` of its surface seen by 3 views scores the deviation of ``photo_consistency``'s
no-texture level (0.15), so that a search cannot buy agreement by seeing little.

Clusters: the per-instance (one texture in every view) true clusters of the ladder-configured worlds at
96 px; each weight of :data:`WEIGHTS` from the same seeded start. Run on worlds 601 and 602 (2026-12-25):
no weight brought a cluster within 15 degrees, so none was chosen and no held-out worlds were run.
Writes ``benchmarks/profiles/photo-anneal.md`` and ``.json``.
Run: ``OMP_NUM_THREADS=1 .venv/bin/python benchmarks/profiles/photo_anneal.py [seeds...]``.
"""

import json
import multiprocessing as mp
import sys
import time
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np
import photo_consistency as pc
import torch
from coherence_anneal import anneal
from silhouette_search import SEARCH_RESOLUTION, random_start, rotation_error

from miner_core.bench.common import machine_info
from miner_core.geometry.cameras import Camera
from miner_core.recon.coherence import SilhouetteCoherence

STEPS = 4000
WEIGHTS = (0.0, 1.0, 3.0)
MIN_COVERAGE = 0.03
NO_TEXTURE_DEV = 0.15


def deviation(images: list[np.ndarray], masks: list[np.ndarray], cams: list[Camera], tol: int) -> float:
    s = pc.photo_score(images, masks, cams, tol)
    return s["median_dev"] if s["coverage"] >= MIN_COVERAGE else NO_TEXTURE_DEV


def weighted_deviation(weight: float, images: list[np.ndarray], masks: list[np.ndarray], cams: list[Camera],
                       tol: int) -> float:  # fmt: skip
    return weight * deviation(images, masks, cams, tol)


def world_rows(seed: int) -> list[dict[str, Any]]:
    torch.set_num_threads(1)
    pc.RESOLUTION = SEARCH_RESOLUTION
    rows = []
    for inst, truth, masks, images, tol in pc.per_instance_clusters(seed):
        t0 = time.perf_counter()
        start = random_start(truth, np.random.default_rng([seed, inst.id]))
        row: dict[str, Any] = {
            "seed": seed,
            "instance": inst.id,
            "family": inst.family,
            "start_deg": rotation_error(start, truth),
            "truth_dev": deviation(images, masks, truth, tol),
        }
        for w in WEIGHTS:
            penalty = None if w == 0 else partial(weighted_deviation, w, images, masks, tol=tol)
            found = anneal(masks, start, tol, np.random.default_rng([seed, inst.id, 1]), penalty, STEPS)
            row[f"weight {w:g}"] = {
                "rotation_error_deg": rotation_error(found, truth),
                "dev": deviation(images, masks, found, tol),
                "coherence": round(SilhouetteCoherence(masks, found, tolerance_px=tol).score(), 4),
            }
        row["seconds"] = round(time.perf_counter() - t0, 1)
        print(row, flush=True)
        rows.append(row)
    return rows


def main() -> None:
    seeds = tuple(int(s) for s in sys.argv[1:]) or (601, 602)
    t0 = time.perf_counter()
    with mp.get_context("spawn").Pool(len(seeds)) as pool:
        rows = [r for rs in pool.map(world_rows, seeds) for r in rs]
    summary = {
        f"weight {w:g}": {
            "rotation_error_median_deg": float(np.median([r[f"weight {w:g}"]["rotation_error_deg"] for r in rows])),
            "within_15_deg": sum(r[f"weight {w:g}"]["rotation_error_deg"] <= 15 for r in rows),
        }
        for w in WEIGHTS
    }
    info = machine_info()
    out = {
        "machine": info,
        "seeds": seeds,
        "steps": STEPS,
        "wall_seconds": round(time.perf_counter() - t0, 1),
        "summary": summary,
        "rows": rows,
    }
    Path("benchmarks/profiles/photo-anneal.json").write_text(json.dumps(out, indent=1))
    write_md(out)


def write_md(out: dict[str, Any]) -> None:
    info, keys = out["machine"], [f"weight {w:g}" for w in WEIGHTS]
    lines = [
        "# Annealing the silhouette coherence with a photo-consistency term (issue 16)",
        "",
        f"On {info['cpu']} ({info['cpus']} CPUs), torch {info['torch']}, one process per world. Command: "
        "`OMP_NUM_THREADS=1 .venv/bin/python benchmarks/profiles/photo_anneal.py "
        f"{' '.join(map(str, out['seeds']))}` (method in its docstring; {out['steps']} proposals; "
        f"{out['wall_seconds'] / 60:.0f} minutes).",
        "",
        "Each cell: the median rotation error of the annealed set (degrees); its chromaticity deviation "
        "(the truth's in the third column) and silhouette coherence.",
        "",
        "| world | cluster | start (deg) | truth's deviation | " + " | ".join(keys) + " |",
        "| --- | --- | --- | --- | " + " | ".join("---" for _ in keys) + " |",
    ]
    for r in out["rows"]:
        cells = [f"{r[k]['rotation_error_deg']:.0f}; {r[k]['dev']:.4f}, {r[k]['coherence']:.3f}" for k in keys]
        lines.append(
            f"| {r['seed']} | {r['instance']} {r['family']} | {r['start_deg']:.0f} | {r['truth_dev']:.4f} | "
            + " | ".join(cells)
            + " |"
        )
    lines += [
        "",
        "Summary: "
        + "; ".join(
            f"{k}: median {v['rotation_error_median_deg']:.0f} deg, {v['within_15_deg']} within 15"
            for k, v in out["summary"].items()
        ),
    ]
    Path("benchmarks/profiles/photo-anneal.md").write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
