"""Can the silhouettes alone find the cameras that the keypoints do not offer? (issue 16, a diagnosis)

The pose search (:func:`~miner_core.recon.coherence.select_poses`) chooses each view's level camera among its
keypoint hypotheses by silhouette coherence; on the ladder's worlds its choices are 50-80 degrees off
(``keypoint-consistency.md``, ``part-coherence.md``). This profile takes the keypoints out of the
hypotheses: each view may take any of a keypoint-free grid of level poses (200 viewing directions of a
Fibonacci sphere, those within 14 degrees of the poles left out; the view's translation kept, so the
object's centre stays where the keypoint start put it), and the coherence is climbed by the same steepest
ascent (each move: of every view's grid poses, the one that raises the coherence most, at a 32^3 grid;
at most three times as many moves as views; stops below a gain of 1e-3). It runs

* from the true cameras (is the truth a local maximum of the coherence?),
* from the pose search's selection of each depth-reversal twin (does the grid lead it to the truth?),
* from 4 random starts per twin (every view a random level pose, translation from the twin's start; does a
  wider search find the truth?),

and every result is scored with the coherence the pose search uses (48^3, tolerance 3 % of the silhouettes'
size) and its median rotation error (robust alignment, no reflection). Worlds 601 and 602 at 96 px, the true
clusters, the stand-in backbone's co-part keypoints (rung 4 of the ladder, not the ladder's seeds), one
torch thread per world, the two worlds in two processes. Nothing is chosen here.
Writes ``benchmarks/profiles/silhouette-search.md`` and ``.json``.
Run: ``.venv/bin/python benchmarks/profiles/silhouette_search.py`` (14 minutes on 2 cores; ``--summary-only``
writes the summary and the tables again from the committed ``.json``).
"""

import json
import multiprocessing as mp
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from keypoint_consistency import copart_start  # the sibling profile: run from this folder's scripts

from miner_core.bench.common import machine_info
from miner_core.bench.ladder import ladder_world
from miner_core.features.backbones import resolve_backbone
from miner_core.geometry.cameras import Camera
from miner_core.geometry.upright import estimate_up, sphere_directions, upright_rotation
from miner_core.metrics.cameras import rotation_errors
from miner_core.recon.coherence import SilhouetteCoherence, carving_tolerance_px, select_poses
from miner_core.settings import get_settings

SEEDS = (601, 602)
SIZE = 96
BACKBONE = "silhouette"
RESTARTS = 4
DIRECTIONS = 200
SEARCH_RESOLUTION = 32


def rotation_error(cams: list[Camera], truth: list[Camera]) -> float:
    return round(float(rotation_errors(np.stack([c.R for c in cams]), np.stack([c.R for c in truth]),
                                       allow_reflection=False, robust=True).median_deg), 1)  # fmt: skip


def grid_ascent(masks: list[np.ndarray], start: list[Camera], tol: int) -> list[Camera]:
    """The steepest ascent of the module docstring from ``start``; the up direction is ``start``'s."""
    u = estimate_up(np.stack([c.R for c in start]))
    d = sphere_directions(DIRECTIONS)
    Rs = upright_rotation(d[np.abs(d @ u) < 0.97], u)
    coh = SilhouetteCoherence(masks, start, resolution=SEARCH_RESOLUTION, tolerance_px=tol)
    hyps = []
    for k, c in enumerate(start):
        cams = [Camera(R=R, t=c.t, K=c.K, width=c.width, height=c.height) for R in Rs]
        hyps.append([(h, coh.project(k, h)) for h in cams])
    coh.climb(hyps, coh.score(), 3 * len(start), 1e-3)  # the pose search's ascent
    return list(coh.cameras)


def random_start(start: list[Camera], rng: np.random.Generator) -> list[Camera]:
    """Each view a random level pose (direction uniform on the sphere away from the poles), its translation kept."""
    u = estimate_up(np.stack([c.R for c in start]))
    out = []
    for c in start:
        while True:
            d = rng.normal(size=3)
            d /= np.linalg.norm(d)
            if abs(d @ u) < 0.97:
                break
        out.append(Camera(R=upright_rotation(d, u), t=c.t, K=c.K, width=c.width, height=c.height))
    return out


def cluster_row(scene: Any, inst: Any, bb: Any, folder: Path, rng: np.random.Generator) -> dict[str, Any]:
    try:
        _, frame, st, ims = copart_start(scene, inst, bb, folder)
    except Exception as e:  # too few keypoints: recorded
        return {"error": str(e)}
    truth = [scene.camera(i) for i in ims]
    masks = frame.masks
    tol = carving_tolerance_px(masks, 0.03)

    def scored(cams: list[Camera]) -> list[float]:
        return [round(SilhouetteCoherence(masks, cams, tolerance_px=tol).score(), 3), rotation_error(cams, truth)]

    row: dict[str, Any] = {"truth": scored(truth)[0], "from_truth": scored(grid_ascent(masks, truth, tol)),
                           "selection": [], "selection_ascent": [], "random": []}  # fmt: skip
    for tw in st.twins:
        sel = select_poses(masks, tw, st.W, st.fact.inliers)
        row["selection"].append(scored(sel.cameras))
        row["selection_ascent"].append(scored(grid_ascent(masks, sel.cameras, tol)))
        for _ in range(RESTARTS):
            row["random"].append(scored(grid_ascent(masks, random_start(tw.cameras, rng), tol)))
    return row


def world_rows(seed: int) -> list[dict[str, Any]]:
    torch.set_num_threads(1)
    bb = resolve_backbone(BACKBONE, None, get_settings().weights_dir, "cpu", strict=True).backbone
    rng = np.random.default_rng(0)
    rows = []
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        scene = ladder_world(tmp / "w", seed, SIZE)
        for inst in scene.truth.instances:
            t0 = time.perf_counter()
            r = {"seed": seed, "instance": inst.id, "family": inst.family,
                 **cluster_row(scene, inst, bb, tmp / f"c-{inst.id}", rng)}  # fmt: skip
            r["seconds"] = round(time.perf_counter() - t0, 1)
            print(r, flush=True)
            rows.append(r)
    return rows


def summarise(rows: list[dict[str, Any]]) -> dict[str, Any]:
    ok = [r for r in rows if "error" not in r]
    # the highest coherence any search reached (of equal ones the nearest the truth)
    found = [max(r["selection_ascent"] + r["random"], key=lambda x: (x[0], -x[1])) for r in ok]
    return {
        "clusters": len(ok),
        "failed": len(rows) - len(ok),
        "truth_a_local_maximum_within_5_deg": sum(r["from_truth"][1] <= 5 for r in ok),
        "best_found_at_or_above_truth": sum(f[0] >= r["truth"] - 1e-3 for f, r in zip(found, ok, strict=True)),
        "best_found_at_or_above_truth_and_over_30_deg_off": sum(
            f[0] >= r["truth"] - 1e-3 and f[1] > 30 for f, r in zip(found, ok, strict=True)),
        "best_found_at_or_above_truth_rotation_error_deg": [
            f[1] for f, r in zip(found, ok, strict=True) if f[0] >= r["truth"] - 1e-3],
        "best_found_rotation_error_median_deg": float(np.median([f[1] for f in found])),
        "random_rotation_error_median_deg": float(np.median([x[1] for r in ok for x in r["random"]])),
        "selection_rotation_error_median_deg": float(np.median([x[1] for r in ok for x in r["selection"]])),
    }  # fmt: skip


def main() -> None:
    t0 = time.perf_counter()
    path = Path("benchmarks/profiles/silhouette-search.json")
    if "--summary-only" in sys.argv:  # the summary and the tables again from the committed rows
        out = json.loads(path.read_text())
        rows, info = out["rows"], out["machine"]
        out["summary"] = summary = summarise(rows)
    else:
        with mp.get_context("spawn").Pool(len(SEEDS)) as pool:
            rows = [r for rs in pool.map(world_rows, SEEDS) for r in rs]
        summary = summarise(rows)
        info = machine_info()
        out = {"machine": info, "wall_seconds": round(time.perf_counter() - t0, 1), "summary": summary, "rows": rows}
    path.write_text(json.dumps(out, indent=1))

    def cell(x: list[float]) -> str:
        return f"{x[0]:.3f} ({x[1]:.0f})"

    lines = ["# Silhouette coherence over keypoint-free poses: can the silhouettes find the cameras? (issue 16)", "",
             f"{time.strftime('%Y-%m-%d')} on {info['cpu']} ({info['cpus']} CPUs), torch {info['torch']}, no GPU. "
             "Command: `.venv/bin/python benchmarks/profiles/silhouette_search.py` (method in its docstring; "
             f"worlds {SEEDS[0]} and {SEEDS[1]} at {SIZE} px, the stand-in's co-part keypoint start, "
             f"{RESTARTS} random starts per twin; {out['wall_seconds'] / 60:.0f} minutes).", "",
             "Each cell: silhouette coherence (median rotation error, degrees).", "",
             "| world | cluster | truth | ascent from the truth | selection, each twin | ascent from it | "
             "best 3 of the random starts |",
             "| --- | --- | --- | --- | --- | --- | --- |"]  # fmt: skip
    for r in rows:
        if "error" in r:
            lines.append(f"| {r['seed']} | {r['instance']} {r['family']} | failed: {r['error'][:60]} | | | | |")
            continue
        rnd = sorted(r["random"], reverse=True)[:3]
        lines.append(f"| {r['seed']} | {r['instance']} {r['family']} | {r['truth']:.3f} | {cell(r['from_truth'])} | "
                     f"{'; '.join(map(cell, r['selection']))} | {'; '.join(map(cell, r['selection_ascent']))} | "
                     f"{'; '.join(map(cell, rnd))} |")  # fmt: skip
    lines += ["", "Summary: " + ", ".join(f"{k.replace('_', ' ')} {v}" for k, v in summary.items())]
    Path("benchmarks/profiles/silhouette-search.md").write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
