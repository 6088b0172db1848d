"""Does a vote-tolerant silhouette coherence help the pose search on occluded worlds? (issue 16 part 2)

The ladder (``benchmarks/ladder.md``) shows that one occluded mask carves a hard visual hull badly, and the
pose search's coherence (:class:`miner_core.recon.coherence.SilhouetteCoherence`) carves a hard hull. Here
its ``misses`` (``ReconConfig.coherence_misses``: the share of the other views that may carve a voxel
before it goes) is set to 0.2 against 0 (the default), on the ladder's rung 3 (true clusters, corrupted
oracle keypoints, the pose search and bundle adjustment; :func:`miner_core.bench.ladder._oracle_keypoint_rung`).
Chosen on the ladder's seeds 501 and 502 at 96 px (a first trial: mean F1 0.472 -> 0.556, median rotation
error 57 -> 37 degrees over 8 shapes); reported here on pipeline worlds of seeds 601 and 602, which nothing
else uses, at 96 and 128 px. Writes ``benchmarks/profiles/coherence-misses.md`` and ``.json``.
Run: ``.venv/bin/python benchmarks/profiles/coherence_misses.py`` (about 15 minutes on 2 cores).
"""

import json
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from miner_core.bench import ladder
from miner_core.bench.common import machine_info
from miner_core.io.meshes import load_mesh
from miner_core.recon.optimize import ReconConfig

torch.set_num_threads(2)
SEEDS, SIZES, MISSES = (601, 602), (96, 128), (0.0, 0.2)
rows = []
with tempfile.TemporaryDirectory() as tmp:
    for size in SIZES:
        for seed in SEEDS:
            scene = ladder.ladder_world(Path(tmp) / f"w{seed}-{size}", seed, size)
            for inst in scene.truth.instances:
                gt = load_mesh(scene.path(inst.mesh))
                cams = [scene.camera(i) for i in scene.images_of(inst.id)]
                row = {"seed": seed, "px": size, "instance": inst.id, "family": inst.family}
                for m in MISSES:
                    t0 = time.perf_counter()
                    r = ladder._oracle_keypoint_rung(scene, inst, cams, gt, ReconConfig(coherence_misses=m))
                    row[str(m)] = {"f1": r["f1"], "rotation_error_deg": r.get("rotation_error_deg"),
                                   "seconds": round(time.perf_counter() - t0, 1)}  # fmt: skip
                print(row, flush=True)
                rows.append(row)


def stats(px: int | None) -> dict[str, dict[str, float | int | None]]:
    at = [r for r in rows if px is None or r["px"] == px]
    both = [r for r in at if all(r[str(m)]["f1"] is not None for m in MISSES)]
    out = {}
    for m in MISSES:
        rot = [r[str(m)]["rotation_error_deg"] for r in both]
        f1 = [r[str(m)]["f1"] for r in both]
        out[str(m)] = {"shapes": len(both), "f1_mean": float(np.mean(f1)) if f1 else None,
                       "rotation_error_median_deg": float(np.median(rot)) if rot else None}  # fmt: skip
    return out


summary = {f"{px} px" if px else "all": stats(px) for px in (*SIZES, None)}
info = machine_info()
Path("benchmarks/profiles/coherence-misses.json").write_text(json.dumps({"machine": info, "summary": summary,
                                                                         "rows": rows}, indent=1))  # fmt: skip
lines = ["# Vote-tolerant silhouette coherence in the pose search", "",
         f"`benchmarks/profiles/coherence_misses.py`, {time.strftime('%Y-%m-%d', time.gmtime())} on {info['cpu']} "
         f"({info['cpus']} CPUs): the ladder's rung 3 (true clusters, corrupted oracle keypoints, pose search, bundle "
         f"adjustment) on held-out pipeline worlds {list(SEEDS)}, `coherence_misses` 0 (the default) against 0.2. "
         "Mean F1@0.05 after CPD over the shapes that both reconstruct; median rotation error.", "",
         "| worlds | shapes | F1, misses 0 | F1, misses 0.2 | rotation, 0 | rotation, 0.2 |",
         "| --- | --- | --- | --- | --- | --- |"]  # fmt: skip
for k, v in summary.items():
    a, b = v["0.0"], v["0.2"]
    lines.append(f"| {k} | {a['shapes']} | {a['f1_mean']:.3f} | {b['f1_mean']:.3f} | "
                 f"{a['rotation_error_median_deg']:.1f} | {b['rotation_error_median_deg']:.1f} |")  # fmt: skip
lines += ["", "| seed | px | shape | F1, 0 | F1, 0.2 | rotation, 0 | rotation, 0.2 |",
          "| --- | --- | --- | --- | --- | --- | --- |"]
for r in rows:
    a, b = r["0.0"], r["0.2"]

    def f(x: float | None, p: int = 3) -> str:
        return "-" if x is None else f"{x:.{p}f}"

    lines.append(f"| {r['seed']} | {r['px']} | {r['instance']} {r['family']} | {f(a['f1'])} | {f(b['f1'])} | "
                 f"{f(a['rotation_error_deg'], 1)} | {f(b['rotation_error_deg'], 1)} |")  # fmt: skip
Path("benchmarks/profiles/coherence-misses.md").write_text("\n".join(lines) + "\n")
print("\n".join(lines[:12]))
