"""Which of the pose search's runs should a cluster keep: the lowest loss (the race, today) or the
silhouette-selected cameras'? (issue 16, a diagnosis; it changes no default)

``translation_rung.py`` found on the ladder's held-out worlds (501 and 502 at 96 px) that the pose search's
race by reprojection loss keeps the best F1 of its runs on few shapes, and that one bundle adjustment from
the search's silhouette-selected cameras scores more than the search (stand-in 0.552 against 0.533, DINOv2
0.542 against 0.477). Measured there, that cannot choose a default; this profile measures it on other worlds
(601 and 602 at 96 px, the true clusters, the world's masks), which is where a policy may be chosen:

* ``pipeline``: :func:`~miner_core.recon.pose_search.search_poses` as the pipeline runs it (the run kept by
  the race and the reselection, by loss);
* ``keypoints`` and ``selected``: one bundle adjustment (:func:`~miner_core.recon.optimize.reconstruct`,
  the default configuration) from the kept twin's keypoint cameras, and from its silhouette-selected ones,
  each to the end.

Each is meshed and scored as the ladder scores its rungs (F1@0.05 after CPD alignment), with its converged
reprojection loss. The summary gives each policy's mean F1, how often the lowest loss of the three is the
best F1, and the rank correlation of loss with F1 over the three runs of a cluster.
Writes ``benchmarks/profiles/race-choice.md`` and ``.json`` (``race-choice-dinov2`` for DINOv2; other
``SEEDS`` than 601 and 602 add ``-<seed>-<seed>``).
Run: ``OMP_NUM_THREADS=1 .venv/bin/python benchmarks/profiles/race_choice.py`` (``BACKBONE`` env, default the
weights-free stand-in ``silhouette``; ``SEEDS``, default ``601,602``).
"""

import json
import multiprocessing as mp
import os
import time
from pathlib import Path
from typing import Any

import numpy as np
from scipy.stats import spearmanr
from translation_rung import scored, start_instance, world_rows

from miner_core.bench.common import machine_info, write_profile
from miner_core.recon.optimize import reconstruct
from miner_core.recon.pose_search import search_poses

SEEDS = tuple(int(s) for s in os.environ.get("SEEDS", "601,602").split(","))
SIZE = 96
BACKBONE = os.environ.get("BACKBONE", "silhouette")
RUNS = ("pipeline", "keypoints", "selected")
SUFFIX = "" if BACKBONE == "silhouette" else f"-{BACKBONE.split('_')[0]}"


def instance_row(scene: Any, inst: Any, backbone: Any, tmp: Path) -> dict[str, Any]:
    row, c = start_instance(scene, inst, backbone, tmp)
    if c is None:
        return row
    found = search_poses(c.masks, c.start.twins, c.start.W, c.start.fact.inliers, c.cfg, names=c.stems)
    row["chosen"] = found.best.chosen
    row["pipeline"] = scored(found.best.result, c.masks, c.truth, c.gt, list(found.init.cameras))
    for name, cams in (("keypoints", list(found.init.cameras)), ("selected", list(found.selection.cameras))):
        row[name] = scored(reconstruct(c.masks, cams, c.cfg), c.masks, c.truth, c.gt, cams)
    return row


def shown(row: dict[str, Any]) -> tuple[dict[str, Any], dict[str, Any]]:
    return {k: v for k, v in row.items() if k not in RUNS}, {n: row[n]["f1"] for n in RUNS if n in row}


def seed_rows(seed: int) -> list[dict[str, Any]]:
    return world_rows(seed, BACKBONE, SIZE, instance_row, shown)


def summary(rows: list[dict[str, Any]]) -> dict[str, Any]:
    ok = [r for r in rows if "pipeline" in r]
    out: dict[str, Any] = {"shapes": len(rows), "started": len(ok)}
    for name in RUNS:
        out[f"{name} f1_mean"] = round(float(np.mean([r[name]["f1"] or 0.0 for r in ok])), 4)
    best = [max(RUNS, key=lambda n: r[n]["f1"] or 0.0) for r in ok]
    lowest = [min(RUNS, key=lambda n: r[n]["loss"]) for r in ok]
    out["lowest loss is the best f1"] = sum(b == lo for b, lo in zip(best, lowest, strict=True))
    out["best f1 per run"] = {n: best.count(n) for n in RUNS}
    out["lowest loss per run"] = {n: lowest.count(n) for n in RUNS}
    rho = [spearmanr([r[n]["loss"] for n in RUNS], [r[n]["f1"] or 0.0 for n in RUNS])[0] for r in ok]
    out["loss-f1 rank correlation median"] = round(float(np.nanmedian(rho)), 3)
    out["pipeline chose"] = {c: sum(r["chosen"] == c for r in ok) for c in sorted({r["chosen"] for r in ok})}
    return out


def main() -> None:
    t0 = time.perf_counter()
    with mp.get_context("spawn").Pool(2) as pool:
        rows = [r for rs in pool.map(seed_rows, SEEDS) for r in rs]
    s = summary(rows)
    res = {"machine": machine_info(), "seconds": round(time.perf_counter() - t0), "backbone": BACKBONE,
           "seeds": SEEDS, "summary": s, "rows": rows}  # fmt: skip
    body = ["| figure | value |", "| --- | --- |", *[f"| {k} | {v} |" for k, v in s.items()], "",
            "Per shape: each run's F1 (converged reprojection loss, median rotation error in degrees) and the "
            "run the pipeline's race kept.", "",
            "| world | cluster | views | kept | " + " | ".join(RUNS) + " |",
            "| --- | --- | --- | --- | " + " | ".join("---" for _ in RUNS) + " |"]  # fmt: skip
    for r in rows:
        head = f"| {r['seed']} | {r['instance']} {r['family']} ({r['texture']}) | "
        if "pipeline" not in r:
            body.append(head + f"- | failed: {r['error'][:70]} |" + " |" * len(RUNS))
            continue
        cells = [f"{r[n]['f1'] or 0:.3f} ({r[n]['loss']:.4f}, {r[n]['end_deg']:.0f})" for n in RUNS]
        body.append(head + f"{r['views']} | {r['chosen']} | " + " | ".join(cells) + " |")
    seeds = ",".join(map(str, SEEDS))
    stem = f"race-choice{SUFFIX}" + ("" if SEEDS == (601, 602) else "-" + "-".join(map(str, SEEDS)))
    write_profile(stem, res, f"The pose search's runs, and which to keep ({BACKBONE}; issue 16)",
                  f"method in its docstring; worlds {seeds} at {SIZE} px", body,
                  f"BACKBONE={BACKBONE} SEEDS={seeds} OMP_NUM_THREADS=1 .venv/bin/python "
                  "benchmarks/profiles/race_choice.py")  # fmt: skip
    print(json.dumps(s, indent=1))


if __name__ == "__main__":
    main()
