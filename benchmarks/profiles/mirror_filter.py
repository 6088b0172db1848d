"""Does the mirror symmetry of a mined shape tell right cameras from wrong ones? (issue 16; chooses a default)

The reprojection loss does not (``coherence-anneal.md``, ``silhouette-search.md``): wrong cameras carve shapes
that fit every silhouette. Each true cluster of worlds 601 and 602 (the ladder's configuration, not its
seeds) at 96 and 128 px is reconstructed as rung 4 of the ladder does it (co-part keypoints of the stand-in
backbone, the pose search, the bundle adjustment:
:func:`~miner_core.recon.cluster_reconstruction.reconstruct_cluster`), and its mesh is scored by F1@0.05
against the truth and by its mirror asymmetry about its best vertical plane
(:func:`~miner_core.recon.symmetry.mirror_asymmetry`, the up direction of its own cameras; the report's
``mirror_asymmetry``), beside the true mesh's (the sampling floor). These worlds choose the default of
``accept_max_asymmetry`` as the threshold bench chooses the loss's: the cut of best F0.5 when the shapes with
F1 >= 0.5 are the good ones (:func:`~miner_core.evaluation.run_scoring.choose_accept_threshold`, the asymmetry
in place of the loss). Also the rule with the default loss threshold joined. One torch thread per process,
two processes. Writes ``benchmarks/profiles/mirror-filter.md`` and ``.json``.
Run: ``.venv/bin/python benchmarks/profiles/mirror_filter.py`` (``--summary-only`` rewrites the table from the
committed ``.json``).
"""

import json
import multiprocessing as mp
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import torch

from miner_core.bench.common import machine_info
from miner_core.bench.ladder import _cluster_folder, _scored, ladder_world
from miner_core.evaluation.run_scoring import choose_accept_threshold
from miner_core.features.backbones import resolve_backbone
from miner_core.io.meshes import load_mesh
from miner_core.recon.cluster_reconstruction import reconstruct_cluster
from miner_core.recon.optimize import ReconConfig
from miner_core.recon.symmetry import mirror_asymmetry
from miner_core.settings import Settings, get_settings
from miner_core.synthetic.scene import Scene

JOBS = ((601, 96), (602, 96), (601, 128), (602, 128))
GOOD_F1 = 0.5
OUT = Path("benchmarks/profiles/mirror-filter")


def true_cluster_folders(seed: int, size: int) -> Iterator[tuple[Scene, Any, Path]]:
    """The ladder's world ``seed`` at ``size`` px (in a temporary folder, gone after the last): each true
    cluster as ``(scene, instance, images)``, ``images`` a folder linking its images (masks beside it), as rung 4
    of the ladder reconstructs it."""
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        scene = ladder_world(tmp / "w", seed, size)
        for inst in scene.truth.instances:
            ims = scene.images_of(inst.id)
            yield scene, inst, _cluster_folder(scene, [Path(i.file).name for i in ims], tmp / f"c-{inst.id}")


def world_rows(job: tuple[int, int]) -> list[dict[str, Any]]:
    seed, size = job
    torch.set_num_threads(1)
    bb = resolve_backbone("silhouette", None, get_settings().weights_dir, "cpu", strict=True).backbone
    rows = []
    for scene, inst, images in true_cluster_folders(seed, size):
        row: dict[str, Any] = {"seed": seed, "px": size, "instance": inst.id, "family": inst.family}
        gt = load_mesh(scene.path(inst.mesh))
        row["truth_asymmetry"] = round(mirror_asymmetry(gt, np.array([0.0, 1.0, 0.0])).asymmetry, 4)
        try:
            out = reconstruct_cluster(images, images.parent / "out", ReconConfig(), backbone=bb)
        except Exception as e:  # too few keypoints: recorded
            row["error"] = str(e)[:120]
        else:
            c = out.report.cluster
            row.update(f1=round(float(_scored(load_mesh(out.mesh_ply), gt)["f1"]), 4),
                       loss=round(c.reprojection_loss, 4), asymmetry=c.mirror_asymmetry)  # fmt: skip
        print(row, flush=True)
        rows.append(row)
    return rows


def accepted(ok: list[dict[str, Any]], asym: float, loss: float) -> dict[str, Any]:
    acc = [r for r in ok if r["asymmetry"] <= asym and r["loss"] <= loss]
    n_good = sum(r["f1"] >= GOOD_F1 for r in ok)
    return {"accepted": len(acc),
            "precision": round(sum(r["f1"] >= GOOD_F1 for r in acc) / len(acc), 3) if acc else None,
            "recall": round(sum(r["f1"] >= GOOD_F1 for r in acc) / n_good, 3) if n_good else None,
            "mean_f1_accepted": round(float(np.mean([r["f1"] for r in acc])), 4) if acc else None}  # fmt: skip


def choose(rows: list[dict[str, Any]]) -> dict[str, Any]:
    ok = [r for r in rows if "f1" in r]
    c = choose_accept_threshold([r["asymmetry"] for r in ok], [r["f1"] for r in ok], GOOD_F1, 0.5)
    t = round(c.threshold, 4)
    loss = float(Settings.model_fields["accept_max_loss"].default)
    return {"threshold": t, "shapes": len(ok), "good": c.n_good, "f05": round(c.f_beta, 3),
            **accepted(ok, t, float("inf")), "mean_f1_all": round(float(np.mean([r["f1"] for r in ok])), 4),
            "with the default loss threshold": accepted(ok, t, loss)}  # fmt: skip


def write(out: dict[str, Any]) -> None:
    info, s = out["machine"], out["summary"]
    lines = ["# Mirror asymmetry of the mined shapes against their F1 (issue 16)", "",
             f"{out['date']} on {info['cpu']} ({info['cpus']} CPUs), torch {info['torch']}. Command: "
             "`.venv/bin/python benchmarks/profiles/mirror_filter.py` (method in its docstring; rung 4 of the ladder, "
             f"stand-in backbone, worlds 601 and 602 at 96 and 128 px; {out['wall_seconds'] / 60:.0f} minutes).", "",
             "| world | px | cluster | F1@0.05 | reprojection loss | asymmetry | true mesh's asymmetry |",
             "| --- | --- | --- | --- | --- | --- | --- |"]  # fmt: skip
    for r in sorted(out["rows"], key=lambda r: (r.get("asymmetry") or 9, r["seed"])):
        if "error" in r:
            lines.append(f"| {r['seed']} | {r['px']} | {r['instance']} {r['family']} | {r['error'][:60]} | | | "
                         f"{r['truth_asymmetry']:.4f} |")  # fmt: skip
        else:
            lines.append(f"| {r['seed']} | {r['px']} | {r['instance']} {r['family']} | {r['f1']:.3f} | {r['loss']:.4f} "
                         f"| {r['asymmetry']:.4f} | {r['truth_asymmetry']:.4f} |")  # fmt: skip
    chosen = ", ".join(f"{k.replace('_', ' ')} {v}" for k, v in s.items() if not isinstance(v, dict))
    joined = ", ".join(f"{k.replace('_', ' ')} {v}" for k, v in s["with the default loss threshold"].items())
    lines += ["", f"Chosen (the module docstring's rule, good = F1 >= 0.5): {chosen}.", "",
              f"With the default loss threshold joined (the mining run's rule): {joined}."]
    Path(f"{OUT}.md").write_text("\n".join(lines) + "\n")


def main() -> None:
    if "--summary-only" in sys.argv:
        out = json.loads(Path(f"{OUT}.json").read_text())
        out["summary"] = choose(out["rows"])
        Path(f"{OUT}.json").write_text(json.dumps(out, indent=1))
        write(out)
        return
    t0 = time.perf_counter()
    with mp.get_context("spawn").Pool(2) as pool:
        rows = [r for rs in pool.map(world_rows, JOBS) for r in rs]
    out = {"machine": machine_info(), "date": time.strftime("%Y-%m-%d"),
           "wall_seconds": round(time.perf_counter() - t0, 1), "summary": choose(rows), "rows": rows}  # fmt: skip
    Path(f"{OUT}.json").write_text(json.dumps(out, indent=1))
    write(out)


if __name__ == "__main__":
    main()
