"""Can the mirror symmetry choose a cluster's cameras among the pose search's candidates? (issue 16)

The pose search keeps the candidate of lowest converged silhouette loss (``reconstruct_best``), and on these
renders wrong cameras fit the silhouettes as well as right ones (``mirror-anneal.md``); the shapes they carve
are lopsided (``mirror-filter.md``). Here every true cluster of the chosen worlds is reconstructed as rung 4
of the ladder does it (co-part keypoints of the stand-in backbone,
:func:`~miner_core.recon.cluster_reconstruction.reconstruct_cluster`), but at the pose search every start
(each depth-reversal twin's keypoint cameras and its silhouette selection: four) runs to the end, and each
run's mesh is scored: converged loss, the report's reprojection loss, mirror asymmetry about vertical
planes (its own cameras' up), median rotation error against the truth, and F1@0.05 against the true mesh.
The pipeline's own choice is the twin of higher coherence and, of its two starts, the lower loss (without
the re-selection rounds). Rules for choosing among the four are compared in the summary.
One torch thread per process, two processes. Writes ``benchmarks/profiles/candidate-symmetry-<set>.json``
(and ``.md``). Run: ``.venv/bin/python benchmarks/profiles/candidate_symmetry.py tune|heldout``
(tune: worlds 601/602, heldout: 501/502; each at 96 and 128 px).
"""

import json
import multiprocessing as mp
import sys
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from mirror_filter import true_cluster_folders

import miner_core.recon.cluster_reconstruction as cr
from miner_core.bench.common import machine_info
from miner_core.bench.ladder import _rotation_error, _scored
from miner_core.features.backbones import resolve_backbone
from miner_core.io.meshes import load_mesh
from miner_core.recon.candidates import reconstruct_best
from miner_core.recon.coherence import select_poses
from miner_core.recon.mesh import extract_mesh
from miner_core.recon.score import reprojection_error
from miner_core.recon.symmetry import cameras_up, mirror_asymmetry
from miner_core.settings import get_settings

SETS = {"tune": (601, 602), "heldout": (501, 502)}
SIZES = (96, 128)
OUT = Path("benchmarks/profiles/candidate-symmetry")
_CTX: dict[str, Any] = {}


class _Recorded(Exception):
    """Raised after the candidates are scored: the rest of the cluster's reconstruction is not needed."""


def _search(masks: Any, twins: Any, W: Any, inliers: Any, cfg: Any, names: Any = None, **_: Any) -> Any:
    cands, coherence = {}, {}
    for tw in twins:
        twin = "reversed" if tw.reflected else "direct"
        sel = select_poses(masks, tw, W, inliers, misses=cfg.coherence_misses)
        coherence[twin] = sel.coherence_after
        cands[f"{twin}-keypoints"], cands[f"{twin}-silhouette"] = tw.cameras, sel.cameras
    best = reconstruct_best(masks, cands, replace(cfg, race_fraction=1.0), names=names)
    runs = []
    for name, res in best.runs.items():
        fm = extract_mesh(res.field, masks, res.cameras)
        err = reprojection_error(res.field, masks, res.cameras, fm.ious)
        up = cameras_up(np.stack([c.R for c in res.cameras]))
        sym = mirror_asymmetry(fm.mesh, up)
        runs.append({"start": name, "coherence": round(coherence[name.split("-")[0]], 4),
                     "converged": round(best.losses[name], 5), "loss": round(err.cluster_loss, 4),
                     "asymmetry": round(sym.asymmetry, 4), "level": up is not None,
                     "rotation_error_deg": round(_rotation_error(res.cameras, [_CTX["truth"][s] for s in names]), 1),
                     "f1": round(float(_scored(fm.mesh, _CTX["gt"])["f1"]), 4)})  # fmt: skip
    _CTX["runs"] = runs
    raise _Recorded


def world_rows(job: tuple[int, int]) -> list[dict[str, Any]]:
    seed, size = job
    torch.set_num_threads(1)
    cr.search_poses = _search  # the profile's search: every start to the end, each scored
    bb = resolve_backbone("silhouette", None, get_settings().weights_dir, "cpu", strict=True).backbone
    rows = []
    for scene, inst, images in true_cluster_folders(seed, size):
        ims = scene.images_of(inst.id)
        _CTX.update(gt=load_mesh(scene.path(inst.mesh)), truth={Path(i.file).stem: scene.camera(i) for i in ims})
        row: dict[str, Any] = {"seed": seed, "px": size, "instance": inst.id, "family": inst.family}
        t0 = time.perf_counter()
        try:
            cr.reconstruct_cluster(images, images.parent / "out", cr.ReconConfig(), backbone=bb)
        except _Recorded:
            row["runs"] = _CTX.pop("runs")
        except Exception as e:  # too few keypoints: recorded
            row["error"] = str(e)[:120]
        row["seconds"] = round(time.perf_counter() - t0, 1)
        print(json.dumps(row), flush=True)
        rows.append(row)
    return rows


def pipeline_choice(runs: list[dict[str, Any]]) -> dict[str, Any]:
    """The twin of higher coherence (the first of equal), then the lower converged loss of its two starts."""
    twin = max(("direct", "reversed"), key=lambda t: next(r["coherence"] for r in runs if r["start"].startswith(t)))
    return min((r for r in runs if r["start"].startswith(twin)), key=lambda r: r["converged"])


def within(runs: list[dict[str, Any]], margin: float) -> dict[str, Any]:
    """The least asymmetric of the runs whose converged loss is within ``margin`` (relative) of the lowest."""
    low = min(r["converged"] for r in runs)
    return min((r for r in runs if r["converged"] <= low * (1 + margin)), key=lambda r: r["asymmetry"])


RULES = {
    "pipeline (coherent twin, lower loss)": pipeline_choice,
    "lowest loss of four": lambda runs: min(runs, key=lambda r: r["converged"]),
    "least asymmetric of four": lambda runs: min(runs, key=lambda r: r["asymmetry"]),
    "coherent twin, less asymmetric": lambda runs: min(
        (r for r in runs if r["start"].split("-")[0] == pipeline_choice(runs)["start"].split("-")[0]),
        key=lambda r: r["asymmetry"]),
    **{f"least asymmetric within {m:.0%} of lowest loss": (lambda runs, m=m: within(runs, m))
       for m in (0.05, 0.1, 0.2, 0.5)},
    "best F1 of four (oracle)": lambda runs: max(runs, key=lambda r: r["f1"]),
}  # fmt: skip


def summary(rows: list[dict[str, Any]]) -> dict[str, Any]:
    ok = [r for r in rows if "runs" in r]
    out = {}
    for name, rule in RULES.items():
        chosen = [rule(r["runs"]) for r in ok]
        out[name] = {"mean_f1": round(float(np.mean([c["f1"] for c in chosen])), 4),
                     "median_rotation_error_deg": round(float(np.median([c["rotation_error_deg"] for c in chosen])), 1),
                     "mean_asymmetry": round(float(np.mean([c["asymmetry"] for c in chosen])), 4)}  # fmt: skip
    return {"clusters": len(ok), "failed": len(rows) - len(ok), "rules": out}


def write(out: dict[str, Any], path: Path) -> None:
    info, s = out["machine"], out["summary"]
    lines = [f"# Choosing the pose search's start by mirror symmetry: worlds {out['worlds']} (issue 16)", "",
             f"{out['date']} on {info['cpu']} ({info['cpus']} CPUs), torch {info['torch']}. Command: "
             f"`.venv/bin/python benchmarks/profiles/candidate_symmetry.py {out['set']}` (method in its docstring; "
             f"{out['wall_seconds'] / 60:.0f} minutes). {s['clusters']} clusters, {s['failed']} failed.", "",
             "| rule | mean F1@0.05 | median rotation error (deg) | mean asymmetry |",
             "| --- | --- | --- | --- |"]  # fmt: skip
    for name, v in s["rules"].items():
        figs = f"{v['mean_f1']:.3f} | {v['median_rotation_error_deg']:.1f} | {v['mean_asymmetry']:.4f}"
        lines.append(f"| {name} | {figs} |")
    lines += ["", "| world | px | cluster | start | coherence | converged loss | loss | asymmetry | rotation error "
              "| F1 |", "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]  # fmt: skip
    for r in out["rows"]:
        for c in r.get("runs", []):
            figs = (f"{c['coherence']:.3f} | {c['converged']:.4f} | {c['loss']:.4f} | {c['asymmetry']:.4f} "
                    f"| {c['rotation_error_deg']:.0f} | {c['f1']:.3f}")  # fmt: skip
            lines.append(f"| {r['seed']} | {r['px']} | {r['instance']} {r['family']} | {c['start']} | {figs} |")
    path.with_suffix(".md").write_text("\n".join(lines) + "\n")


def main() -> None:
    which = sys.argv[1] if len(sys.argv) > 1 else "tune"
    path = Path(f"{OUT}-{which}.json")
    if "--summary-only" in sys.argv:
        out = json.loads(path.read_text())
        out["summary"] = summary(out["rows"])
    else:
        t0 = time.perf_counter()
        jobs = [(s, px) for px in SIZES for s in SETS[which]]
        with mp.get_context("spawn").Pool(2) as pool:
            rows = [r for rs in pool.map(world_rows, jobs) for r in rs]
        out = {"machine": machine_info(), "date": time.strftime("%Y-%m-%d"), "set": which, "worlds": SETS[which],
               "wall_seconds": round(time.perf_counter() - t0, 1), "summary": summary(rows), "rows": rows}  # fmt: skip
    path.write_text(json.dumps(out, indent=1))
    write(out, path)


if __name__ == "__main__":
    main()
