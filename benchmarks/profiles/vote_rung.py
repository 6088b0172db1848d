"""The voted silhouette cameras as a rung of the ladder: F1 after the bundle adjustment (issue 16)

``consensus_anneal.py`` and ``pairwise_vote.py`` measure the rotations that a vote over independent silhouette
anneals gives. Here the same cameras start the pipeline's bundle adjustment on the ladder's own held-out worlds
(501 and 502 at 96 px, the true clusters, the world's masks), and the mesh is scored as the ladder scores
its rungs (F1@0.05 after CPD alignment), so the figure stands beside ``benchmarks/ladder.md``'s rows.

Per cluster, with nothing of the truth but its up direction (which only fixes the world frame's up; the
errors are taken after one global rotation) and, with ``TRANSLATIONS=true``, its translations (an upper
bound: the pipeline has none). Each view's translation is the truth's or, with ``TRANSLATIONS=silhouette``,
read from its silhouette (``consensus_anneal.silhouette_translations``) and searched, or half of each
(``silhouette-centre``, ``silhouette-depth``: ``consensus_anneal.given_translations``). :data:`RUNS` anneals of
the rotations from random level starts (``coherence_anneal.anneal``, with ``depth_step`` where the
translations are searched, then the grid ascent); the pairwise vote and spectral average of
``pairwise_vote.py``; each voted rotation made level about the voted set's up direction and given the runs'
median translation. Then :func:`miner_core.recon.optimize.reconstruct` with the default configuration
(rotations, translations and focal refined), the mesh and its reprojection loss, against the same from the
first run alone (one anneal: what a single search gives; with ``RUNS=1`` the voted row is that run). Nothing is
tuned.
Writes ``benchmarks/profiles/vote-rung[-<TRANSLATIONS>].md`` and ``.json``; ``SEEDS=a,b`` runs other worlds
than the ladder's (``-a-b`` added to the name; they have no ladder rows, so no ratio to the oracle).
Run: ``RUNS=8 TRANSLATIONS=true OMP_NUM_THREADS=1 .venv/bin/python benchmarks/profiles/vote_rung.py``
(``RESUME_FROM=LOG`` keeps the rows an interrupted run printed to ``LOG``).
"""

import ast
import json
import multiprocessing as mp
import os
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from coherence_anneal import anneal
from consensus_anneal import SUFFIX, TRANSLATIONS, given_translations
from pairwise_vote import spectral_average, vote
from silhouette_search import grid_ascent, random_start, rotation_error

from miner_core.bench.common import machine_info, summary_bullets
from miner_core.bench.ladder import _scored, ladder_world
from miner_core.geometry.cameras import Camera
from miner_core.geometry.upright import estimate_up, upright_rotation
from miner_core.io.images import read_mask
from miner_core.io.meshes import load_mesh
from miner_core.recon.coherence import carving_tolerance_px
from miner_core.recon.mesh import extract_mesh
from miner_core.recon.optimize import ReconConfig, reconstruct
from miner_core.recon.score import reprojection_error

SEEDS = tuple(int(x) for x in os.environ.get("SEEDS", "501,502").split(","))
# other worlds than the ladder's have no ladder rows (no oracle ratio) and write their own files
OUT = f"vote-rung{SUFFIX}" + ("" if SEEDS == (501, 502) else "-" + "-".join(map(str, SEEDS)))
SIZE = 96
RUNS = int(os.environ.get("RUNS", "8"))
RUNGS = ("voted", "one_run")
#: the printed output of an interrupted run (its rows are kept, their clusters not run again), or unset
RESUME_FROM = os.environ.get("RESUME_FROM")


def done_rows() -> dict[tuple[int, int], dict[str, Any]]:
    """The rows that :data:`RESUME_FROM` printed, by (seed, instance)."""
    if not RESUME_FROM:
        return {}
    rows = [ast.literal_eval(x) for x in Path(RESUME_FROM).read_text().splitlines() if x.startswith("{'seed'")]
    return {(r["seed"], r["instance"]): r for r in rows}


def voted_cameras(runs: list[list[Camera]]) -> list[Camera]:
    """One camera set from ``runs`` (each a list of the views' cameras): the voted rotations made level about
    their own up direction, each view's translation the runs' median."""
    Q, w = vote(np.stack([np.stack([c.R for c in r]) for r in runs]))
    R = spectral_average(Q, w)
    u = estimate_up(R)
    out = []
    for v, c in enumerate(runs[0]):
        t = np.median([r[v].t for r in runs], axis=0)
        out.append(Camera(R=upright_rotation(R[v][2], u), t=t, K=c.K, width=c.width, height=c.height))
    return out


def fitted(masks: list[np.ndarray], cams: list[Camera], truth: list[Camera], gt: Any) -> dict[str, Any]:
    """The bundle adjustment from ``cams``, meshed and scored (the start's and the end's rotation error)."""
    res = reconstruct(masks, cams, ReconConfig())
    fm = extract_mesh(res.field, masks, res.cameras)
    loss = reprojection_error(res.field, masks, res.cameras, fm.ious).cluster_loss
    row = _scored(fm.mesh, gt, loss=round(float(loss), 4), start_deg=rotation_error(cams, truth),
                  end_deg=rotation_error(list(res.cameras), truth))  # fmt: skip
    row.pop("mesh", None)
    return row


def world_rows(seed: int) -> list[dict[str, Any]]:
    torch.set_num_threads(1)
    rows = []
    done = done_rows()
    with tempfile.TemporaryDirectory() as tmp:
        scene = ladder_world(Path(tmp) / "w", seed, SIZE)
        for inst in scene.truth.instances:
            if (seed, inst.id) in done:
                rows.append(done[(seed, inst.id)])
                continue
            t0 = time.perf_counter()
            ims = scene.images_of(inst.id)
            truth = [scene.camera(i) for i in ims]
            masks = [read_mask(scene.path(i.mask)) for i in ims]
            gt = load_mesh(scene.path(inst.mesh))
            tol = carving_tolerance_px(masks, 0.03)
            given, depth = given_translations(truth, masks)
            runs = []
            for k in range(RUNS):
                rng = np.random.default_rng([seed, inst.id, k])
                start = random_start(given, rng)
                runs.append(grid_ascent(masks, anneal(masks, start, tol, rng, depth_step=depth), tol))
            row = {
                "seed": seed,
                "instance": inst.id,
                "family": inst.family,
                "texture": inst.texture_mode,
                "runs_deg": [rotation_error(r, truth) for r in runs],
                "one_run": fitted(masks, runs[0], truth, gt),
                "seconds": round(time.perf_counter() - t0, 1),
            }
            # one run votes for itself: its cameras, so its bundle adjustment is not run twice
            row["voted"] = fitted(masks, voted_cameras(runs), truth, gt) if RUNS > 1 else row["one_run"]
            print(row, flush=True)
            rows.append(row)
    return rows


def main() -> None:
    t0 = time.perf_counter()
    with mp.get_context("spawn").Pool(2) as pool:
        rows = [r for rs in pool.map(world_rows, SEEDS) for r in rs]
    ladder = {(r["seed"], r["instance"]): r for r in json.loads(Path("benchmarks/ladder.json").read_text())[
        "rungs_per_shape"] if r["px"] == SIZE}  # fmt: skip
    for r in rows:
        lr = ladder.get((r["seed"], r["instance"]), {})
        r["ladder"] = {k: lr[k]["f1"] for k in lr if isinstance(lr[k], dict) and "f1" in lr[k]}
    summary: dict[str, Any] = {}
    for name in RUNGS:
        f1 = [r[name]["f1"] or 0.0 for r in rows]
        ratio = [(r[name]["f1"] or 0.0) / r["ladder"]["oracle"] for r in rows if "oracle" in r["ladder"]]
        summary[name] = {"f1_mean": round(float(np.mean(f1)), 4),
                         "ratio_to_oracle_mean": round(float(np.mean(ratio)), 4) if ratio else None,
                         "start_deg_median": float(np.median([r[name]["start_deg"] for r in rows])),
                         "end_deg_median": float(np.median([r[name]["end_deg"] for r in rows]))}  # fmt: skip
    for k in ("oracle", "true_cameras", "copart:silhouette", "copart:dinov2_vits14_focus"):
        vals = [r["ladder"].get(k) for r in rows]
        if all(v is None for v in vals):
            continue
        summary[f"ladder {k}"] = {"f1_mean_scored": round(float(np.mean([v for v in vals if v is not None])), 4),
                                  "scored": sum(v is not None for v in vals)}  # fmt: skip
    kept = len(done_rows())
    resumed = f", with {kept} rows kept from an interrupted run's output (`RESUME_FROM`)" if kept else ""
    info = machine_info()
    out = {"machine": info, "runs": RUNS, "translations": TRANSLATIONS, "resumed_rows": kept, "summary": summary,
           "wall_seconds": round(time.perf_counter() - t0, 1), "rows": rows}  # fmt: skip
    Path(f"benchmarks/profiles/{OUT}.json").write_text(json.dumps(out, indent=1))
    whose = ", the ladder's" if SEEDS == (501, 502) else " (not the ladder's: no oracle ratio)"
    lines = [
        "# The voted silhouette cameras as a ladder rung (issue 16)",
        "",
        f"{time.strftime('%Y-%m-%d')} on {info['cpu']} ({info['cpus']} CPUs), torch {info['torch']}, two processes. "
        f"Command: `RUNS={RUNS} TRANSLATIONS={TRANSLATIONS} SEEDS={','.join(map(str, SEEDS))} OMP_NUM_THREADS=1 "
        ".venv/bin/python "
        "benchmarks/profiles/vote_rung.py` (method in its "
        f"docstring; worlds {SEEDS[0]} and {SEEDS[1]} at {SIZE} px{whose}; {out['wall_seconds'] / 60:.0f} "
        f"minutes{resumed}).",
        "",
        "Per shape: F1@0.05 after the bundle adjustment from the voted cameras and from one anneal (the start's and "
        "the end's median rotation error, degrees), beside the ladder's oracle hull and its rung-4 co-part rows.",
        "",
        "| world | cluster | voted F1 (start; end deg) | one run F1 (start; end deg) | oracle | co-part stand-in | "
        "co-part DINOv2 |",
        "| --- | --- | --- | --- | --- | --- | --- |",
    ]
    for r in rows:
        cells = [
            f"{r[n]['f1'] or 0:.3f} ({r[n]['start_deg']:.0f}; {r[n]['end_deg']:.0f})" for n in ("voted", "one_run")
        ]
        lad = [r["ladder"].get(k) for k in ("oracle", "copart:silhouette", "copart:dinov2_vits14_focus")]
        lines.append(f"| {r['seed']} | {r['instance']} {r['family']} ({r['texture']}) | {cells[0]} | {cells[1]} | "
                     + " | ".join("-" if v is None else f"{v:.3f}" for v in lad) + " |")  # fmt: skip
    lines += ["", *summary_bullets(summary)]
    Path(f"benchmarks/profiles/{OUT}.md").write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
