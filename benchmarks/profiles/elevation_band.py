"""An elevation band on the level cameras' keypoint hypotheses (issue 16): measured, not adopted.

Photographs of objects are taken from eye level or above, so a level camera's elevation (the angle of its
viewing direction below the horizon of the estimated up direction) could be limited to a band. Here every
keypoint resection (:func:`miner_core.geometry.upright.resection_costs`: the starts of both depth-reversal
twins and the pose search's hypotheses) keeps only the viewing directions whose elevation lies within
:data:`BAND_DEG`, by wrapping the function for the run; then rung 4 of the ladder
(:func:`miner_core.bench.ladder._copart_rung`: the true cluster, co-part keypoints of the stand-in, the
pipeline's camera stages and bundle adjustment) is scored with and without the band. Worlds 601 and 602 (the
ladder's configuration at 96 px; not the ladder's seeds), one thread for torch and numpy alike (results
depend on the thread count: ``benchmarks/profiles/f1-noise.md``).
Writes ``benchmarks/profiles/elevation-band.md`` and ``.json``.
Run: ``OMP_NUM_THREADS=1 .venv/bin/python benchmarks/profiles/elevation_band.py`` (about 12 minutes: the two
runs side by side).
"""

import json
import multiprocessing
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np
import torch

import miner_core.geometry.upright as upright
import miner_core.recon.coherence as coherence
from miner_core.bench.common import machine_info
from miner_core.bench.ladder import _copart_rung, ladder_world
from miner_core.features.backbones import resolve_backbone
from miner_core.io.meshes import load_mesh
from miner_core.settings import get_settings

SEEDS = (601, 602)
SIZE = 96
BAND_DEG = (-15.0, 75.0)
torch.set_num_threads(1)
_plain = upright.resection_costs


def banded(X: Any, obs: Any, u: Any, K: Any, directions: Any, loss_scale_px: float = 2.0) -> Any:
    """``resection_costs`` over the directions whose camera elevation ``asin(-d . u)`` lies in the band."""
    el = np.degrees(np.arcsin(np.clip(-(directions @ u), -1.0, 1.0)))
    keep = (el >= BAND_DEG[0]) & (el <= BAND_DEG[1])
    return _plain(X, obs, u, K, directions[keep], loss_scale_px)


def use(fn: Any) -> None:
    upright.resection_costs = fn  # resect_upright looks it up in its module
    coherence.resection_costs = fn  # select_poses imported it by name


def run(name: str) -> list[dict[str, Any]]:
    """Rung 4 on every cluster of :data:`SEEDS` with the band (``name == "band"``) or without it."""
    use(banded if name == "band" else _plain)
    bb = resolve_backbone("silhouette", None, get_settings().weights_dir, "cpu", strict=True).backbone
    rows = []
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        for seed in SEEDS:
            scene = ladder_world(tmp / f"w-{seed}", seed, SIZE)
            for inst in scene.truth.instances:
                gt = load_mesh(scene.path(inst.mesh))
                r = _copart_rung(scene, inst, bb, tmp / f"c-{seed}-{inst.id}", gt)
                rows.append({"run": name, "seed": seed, "instance": inst.id, "family": inst.family,
                             **{k: r.get(k) for k in ("f1", "rotation_error_deg", "loss", "error")}})  # fmt: skip
                print(rows[-1], flush=True)
    use(_plain)
    return rows


def main() -> None:
    t0 = time.perf_counter()
    spawn = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(2, mp_context=spawn) as pool:  # the two runs side by side, one thread each
        rows = [r for part in pool.map(run, ("no band", "band")) for r in part]
    summary = {}
    for name in ("no band", "band"):
        sel = [r for r in rows if r["run"] == name and r["f1"] is not None]
        rot = float(np.median([r["rotation_error_deg"] for r in sel]))
        summary[name] = {"scored": len(sel), "f1_mean": round(float(np.mean([r["f1"] for r in sel])), 4),
                         "rotation_error_median_deg": round(rot, 1)}  # fmt: skip
    info = machine_info()
    out = {"machine": info, "wall_seconds": round(time.perf_counter() - t0, 1), "band_deg": BAND_DEG,
           "summary": summary, "rows": rows}  # fmt: skip
    Path("benchmarks/profiles/elevation-band.json").write_text(json.dumps(out, indent=1))
    lines = ["# An elevation band on the level cameras' keypoint hypotheses (issue 16): not adopted", "",
             f"{time.strftime('%Y-%m-%d')} on {info['cpu']} ({info['cpus']} CPUs), torch {info['torch']}, one thread. "
             "Command: `OMP_NUM_THREADS=1 .venv/bin/python benchmarks/profiles/elevation_band.py` (method in its "
             "docstring; "
             f"band {BAND_DEG} degrees; worlds 601 and 602 at {SIZE} px, stand-in backbone).", "",
             "| run | shapes | mean F1 | median rotation error (deg) |", "| --- | --- | --- | --- |"]  # fmt: skip
    for name, s in summary.items():
        lines.append(f"| {name} | {s['scored']} | {s['f1_mean']} | {s['rotation_error_median_deg']} |")
    lines += [
        "",
        "| world | cluster | F1 no band / band | rotation error (deg) | loss |",
        "| --- | --- | --- | --- | --- |",
    ]
    by = {(r["run"], r["seed"], r["instance"]): r for r in rows}
    for r in [r for r in rows if r["run"] == "no band"]:
        b = by[("band", r["seed"], r["instance"])]

        def fmt(x: Any, nd: int) -> str:
            return "-" if x is None else f"{x:.{nd}f}"

        lines.append(f"| {r['seed']} | {r['instance']} {r['family']} | {fmt(r['f1'], 3)} / {fmt(b['f1'], 3)} | "
                     f"{fmt(r['rotation_error_deg'], 0)} / {fmt(b['rotation_error_deg'], 0)} | "
                     f"{fmt(r['loss'], 3)} / {fmt(b['loss'], 3)} |")  # fmt: skip
    Path("benchmarks/profiles/elevation-band.md").write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
