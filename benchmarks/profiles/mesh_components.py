"""Should the mesh keep every piece of the field, not just the largest? (issue 16)

Under the mined cameras a mined mesh often covers only part of its silhouettes (the report's 1 - IoU: IoU
0.32-0.93 on worlds 701 and 702): cameras tens of degrees off leave the field in pieces, and
:func:`miner_core.recon.mesh.extract_mesh` keeps the largest (``largest_component=True``, so floaters go).
Here each mined cluster of ``photo_filter.py``'s runs (worlds 701 and 702, 96 px, DINOv2) is fitted again,
once from the true cameras of its majority instance's views (frozen, as the ladder's rung 2) and once from
its mined cameras (bundle-adjusted, the defaults), and each field is meshed both ways; F1@0.05 after CPD
alignment against the true mesh, and the mean silhouette IoU of the mesh. Nothing is chosen here unless the
figures say so. Writes ``benchmarks/profiles/mesh-components.md`` and ``.json``.
Run: ``OMP_NUM_THREADS=1 .venv/bin/python benchmarks/profiles/mesh_components.py`` (after ``photo_filter.py``).
"""

import json
import multiprocessing as mp
import time
from pathlib import Path
from typing import Any

import numpy as np
from photo_filter import BASE, SEEDS, SIZE, mine

from miner_core.bench.common import machine_info
from miner_core.geometry.cameras import Camera
from miner_core.io.images import read_mask
from miner_core.io.meshes import load_mesh
from miner_core.metrics.shape import evaluate_shape
from miner_core.recon.mesh import extract_mesh
from miner_core.recon.optimize import ReconConfig, reconstruct
from miner_core.synthetic.scene import load_scene

FROZEN = ReconConfig(optimize_rotation=False, optimize_translation=False, optimize_focal=False)


def world_rows(seed: int) -> list[dict[str, Any]]:
    import torch

    torch.set_num_threads(1)
    mine(seed)
    base = BASE / str(seed)
    scene = load_scene(base / "w")
    truth = {Path(im.file).stem: im for im in scene.truth.images}
    rows = []
    for c in json.loads((base / "scores.json").read_text()):
        out = base / "data" / "runs" / f"pf-{seed}" / "clusters" / f"{c['cluster']:03d}" / "out"
        if c["instance"] is None or not (out / "cameras.json").exists():
            continue
        gt = load_mesh(scene.path(next(i for i in scene.truth.instances if i.id == c["instance"]).mesh))
        posed = json.loads((out / "cameras.json").read_text())["images"]
        masks = [read_mask(scene.root / "masks" / f"{im['file']}.png") for im in posed]
        mined = [
            Camera(R=np.asarray(i["R"]), t=np.asarray(i["t"]), K=np.asarray(i["K"]), width=SIZE, height=SIZE)
            for i in posed
        ]
        mine_ = [k for k, im in enumerate(posed) if truth[im["file"]].instance == c["instance"]]
        true_cams = [scene.camera(truth[posed[k]["file"]]) for k in mine_]
        row: dict[str, Any] = {"seed": seed, "cluster": c["cluster"], "family": c["family"], "f1_filed": c["f1"]}
        runs = (("true", [masks[k] for k in mine_], true_cams, FROZEN), ("mined", masks, mined, ReconConfig()))
        for name, ms, cams, cfg in runs:
            res = reconstruct(ms, cams, cfg)
            for largest in (True, False):
                fm = extract_mesh(res.field, ms, res.cameras, largest_component=largest)
                f1 = float(evaluate_shape(fm.mesh, gt, align=True).f1)
                row[f"{name}, {'largest' if largest else 'all'}"] = [round(f1, 3), round(float(fm.ious.mean()), 3)]
        print(row, flush=True)
        rows.append(row)
    return rows


def main() -> None:
    t0 = time.perf_counter()
    with mp.get_context("spawn").Pool(len(SEEDS)) as pool:
        rows = [r for rs in pool.map(world_rows, SEEDS) for r in rs]
    keys = ["true, largest", "true, all", "mined, largest", "mined, all"]
    means = {k: round(float(np.mean([r[k][0] for r in rows])), 3) for k in keys}
    info = machine_info()
    out = {"machine": info, "seeds": SEEDS, "wall_seconds": round(time.perf_counter() - t0, 1), "mean_f1": means,
           "rows": rows}  # fmt: skip
    Path("benchmarks/profiles/mesh-components.json").write_text(json.dumps(out, indent=1))
    lines = [
        "# Meshing the largest piece of the field or every piece (issue 16)",
        "",
        f"{time.strftime('%Y-%m-%d')} on {info['cpu']} ({info['cpus']} CPUs), torch {info['torch']}, one process "
        "per world. Command: `OMP_NUM_THREADS=1 .venv/bin/python benchmarks/profiles/mesh_components.py` (method in "
        f"its docstring; worlds {SEEDS[0]} and {SEEDS[1]}; {out['wall_seconds'] / 60:.0f} minutes).",
        "",
        "Each cell: F1@0.05; the mesh's mean silhouette IoU.",
        "",
        "| world | cluster | " + " | ".join(keys) + " |",
        "| --- | --- | " + " | ".join("---" for _ in keys) + " |",
    ]
    for r in rows:
        cells = [f"{r[k][0]:.3f}; {r[k][1]:.2f}" for k in keys]
        lines.append(f"| {r['seed']} | {r['cluster']} {r['family']} | " + " | ".join(cells) + " |")
    lines += ["", "Mean F1: " + ", ".join(f"{k} {v:.3f}" for k, v in means.items())]
    Path("benchmarks/profiles/mesh-components.md").write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
