"""The ladder's rung 5 with computed masks: what the masks cost the full pipeline on held-out worlds (issue 16)

The ladder (``shapeminer bench --suite ladder``) mines its worlds with the world's own silhouettes, as the
demo does; a user's folder of photographs has none, and the run computes them (``SHAPEMINER_MASK_METHOD``,
u2net by default). Here the ladder's held-out worlds (seeds 501 and 502, nothing chosen on them; the same
worlds, regenerated from their seeds) at 96 and 128 px are mined by the full pipeline with the default
DINOv2-initialised backbone and masks computed by the run's masks stage, and scored as the ladder scores its
rung 5 (:func:`~miner_core.bench.ladder.mined_rungs`: each instance's best shape among the clusters whose
majority it is, F1@0.05 after CPD alignment), beside the ladder's committed rung 5 of the same backbone with
the world's masks and its oracle hull (``benchmarks/ladder.json``). Also the computed masks' IoU with the
world's (median and lowest decile over the images that show an object) and the filter's figures under the
mining run's rule (:func:`~miner_core.bench.ladder.filter_figures`). One torch thread per world, the two
worlds in two processes. Writes ``benchmarks/profiles/computed-masks.md`` and ``.json``.
Run: ``.venv/bin/python benchmarks/profiles/computed_masks.py``
"""

import json
import multiprocessing as mp
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from miner_core.bench.common import machine_info, write_profile
from miner_core.bench.ladder import LADDER_SEEDS, filter_figures, ladder_world, mined_rungs
from miner_core.io.images import list_images, read_mask

SIZES = (96, 128)
BACKBONE = "dinov2_vits14_focus"
LADDER = Path("benchmarks/ladder.json")


def mask_ious(scene: Any, masks_dir: Path) -> list[float]:
    """IoU of each computed mask with the world's, over the images that show an object (a refused image: 0)."""
    out = []
    for p in list_images(scene.root / "images"):
        truth = read_mask(scene.root / "masks" / f"{p.stem}.png")
        if not truth.any():
            continue
        got = masks_dir / f"{p.stem}.png"
        m = read_mask(got) if got.is_file() else np.zeros_like(truth)
        out.append(float((m & truth).sum() / max((m | truth).sum(), 1)))
    return out


def world_rows(seed: int) -> dict[str, Any]:
    from miner_core.settings import Settings, get_settings

    torch.set_num_threads(1)
    per, clusters, ious = {}, [], {}
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        for size in SIZES:
            t0 = time.perf_counter()
            scene = ladder_world(tmp / f"w-{size}", seed, size)
            st = Settings(data_dir=tmp / f"data-{size}", database_url=f"sqlite:///{tmp}/cat-{size}.db",
                          store_url=f"file://{tmp}/store-{size}", backbone=BACKBONE,
                          weights_dir=get_settings().weights_dir, accept_max_loss=1e9, seed=0)  # fmt: skip
            run = f"computed-{seed}-{size}"
            got, cl = mined_rungs(scene, st, run, tmp, None)
            ious[str(size)] = mask_ious(scene, st.data_dir / "runs" / run / "masks")
            per.update({f"{size} {i}": {k: v for k, v in r.items() if k != "mesh"} for i, r in got.items()})
            clusters += [{"seed": seed, "px": size, **{k: v for k, v in c.items() if k != "unexplained"}} for c in cl]
            print(f"world {seed} at {size} px: {len(cl)} clusters in {time.perf_counter() - t0:.0f} s", flush=True)
    return {"seed": seed, "per_instance": per, "clusters": clusters, "mask_iou": ious}


def summarise(worlds: list[dict[str, Any]], ladder: dict[str, Any]) -> dict[str, Any]:
    """Per size: rung 5 with computed masks against the ladder's with the world's masks."""
    oracle = {(r["seed"], r["px"], r["instance"]): r["f1 oracle"] for r in ladder["instances"]}
    given = {(r["seed"], r["px"], r["instance"]): r[f"f1 mined:{BACKBONE}"] for r in ladder["instances"]}
    out = {}
    for px in SIZES:
        comp = {(w["seed"], px, int(k.split()[1])): v["f1"] for w in worlds for k, v in w["per_instance"].items()
                if int(k.split()[0]) == px}  # fmt: skip
        keys = [k for k in oracle if k[1] == px]
        row: dict[str, Any] = {"instances": len(keys)}
        for name, f1s in (("world masks (ladder)", given), ("computed masks", comp)):
            got = [k for k in keys if f1s.get(k) is not None]
            row[name] = {"scored": len(got), "f1_mean": float(np.mean([f1s[k] for k in got])) if got else None,
                         "ratio_to_oracle_mean": float(np.mean([f1s[k] / oracle[k] for k in got])) if got else None}
        ious = [x for w in worlds for x in w["mask_iou"][str(px)]]
        row["mask_iou_median"], row["mask_iou_p10"] = float(np.median(ious)), float(np.percentile(ious, 10))
        cl = [{**c, "seed": (c["seed"], c["px"])} for w in worlds for c in w["clusters"] if c["px"] == px]
        orc = {((s, p), i): f for (s, p, i), f in oracle.items() if p == px}
        row["clusters"] = len(cl)
        row["purity_mean"] = float(np.mean([c["purity"] for c in cl])) if cl else None
        row["filter loss+symmetry"] = filter_figures(cl, orc, None)
        out[str(px)] = row
    return out


def main() -> None:
    t0 = time.perf_counter()
    ladder = json.loads(LADDER.read_text())
    with mp.get_context("spawn").Pool(len(LADDER_SEEDS)) as pool:
        worlds = pool.map(world_rows, LADDER_SEEDS)
    summary = summarise(worlds, ladder)
    res = {"summary": summary, "worlds": worlds, "ladder_commit_date": ladder.get("when"),
           "machine": machine_info(), "seconds": round(time.perf_counter() - t0)}  # fmt: skip

    def f(x: Any) -> str:
        return "-" if x is None else f"{x:.3f}"

    body = ["| px | masks | shapes scored | mean F1 | mean F1 / oracle hull | computed masks' IoU median (p10) | "
            "clusters (mean purity) | filter: accepted, precision, recall, accepted / oracle |",
            "| --- | --- | --- | --- | --- | --- | --- | --- |"]  # fmt: skip
    for px, row in summary.items():
        for name in ("world masks (ladder)", "computed masks"):
            v = row[name]
            extra = ["", "", ""]
            if name == "computed masks":
                fl = row["filter loss+symmetry"]
                extra = [f"{row['mask_iou_median']:.3f} ({row['mask_iou_p10']:.3f})",
                         f"{row['clusters']} ({f(row['purity_mean'])})",
                         f"{fl['accepted']} of {fl['shapes']}, {f(fl['precision'])}, {f(fl['recall'])}, "
                         f"{f(fl['accepted_ratio_to_oracle'])}"]  # fmt: skip
            body.append(f"| {px} | {name} | {v['scored']} of {row['instances']} | {f(v['f1_mean'])} | "
                        f"{f(v['ratio_to_oracle_mean'])} | " + " | ".join(extra) + " |")  # fmt: skip
    write_profile("computed-masks", res, "The ladder's rung 5 with computed masks (issue 16)",
                  f"method in its docstring; worlds {LADDER_SEEDS[0]} and {LADDER_SEEDS[1]} mined with {BACKBONE}; "
                  "the world-mask rows are the committed ladder's", body)


if __name__ == "__main__":
    main()
