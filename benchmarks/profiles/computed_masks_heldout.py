"""What computed masks cost the full pipeline on the ladder's held-out worlds (issue 16)

The ladder (``shapeminer bench --suite ladder``) and ``mirror_filter_heldout.py`` mine the worlds' own
silhouettes, as the demo does; a user's folder of photographs has none, and the run's masks stage computes
them with the default method (``SHAPEMINER_MASK_METHOD``, u2net). Here the same worlds (seeds 501 and 502 at
96 and 128 px, which nothing was chosen on) are mined the same way (rung 5 of the ladder:
:func:`~miner_core.bench.ladder.mined_rungs`, the default DINOv2-initialised backbone, the mining run's rule)
with the masks stage computing every mask, and scored as ``mirror_filter_heldout.py`` scores them: each
instance's best shape against the oracle hull from the true cameras (on the true masks), the filter's
precision and recall as a detector of shapes with F1 >= 0.5, and the accepted shapes' F1 against the oracle's.
Also reported: each world's masks-stage seconds and the computed masks' IoU with the world's (median and
lowest decile over the object images; junk images, whose true mask is empty, left out). The world-mask
figures beside them are ``mirror-filter-heldout.json``'s (the same worlds, code and seeds, run on 2026-12-22).
One torch thread per world, the two worlds in two processes. Writes
``benchmarks/profiles/computed-masks-heldout.md`` and ``.json``.
Run: ``.venv/bin/python benchmarks/profiles/computed_masks_heldout.py`` (``--summary-only`` rewrites the tables
from the committed ``.json``).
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
from cutout_masks import mask_ious  # the sibling profiles: run from this folder's scripts
from mirror_filter_heldout import BACKBONE, SIZES, keyed_by_size  # the same worlds, mined the same way

from miner_core.bench.common import machine_info, write_profile
from miner_core.bench.ladder import LADDER_SEEDS, filter_figures, ladder_world, mined_rungs

NAME = "computed-masks-heldout"
WORLD_MASKS = Path("benchmarks/profiles/mirror-filter-heldout.json")


def world_rows(seed: int) -> dict[str, Any]:
    from sqlalchemy import select

    from miner_core.catalogue.db import open_catalogue
    from miner_core.catalogue.models import Run
    from miner_core.settings import Settings, get_settings

    torch.set_num_threads(1)
    clusters, masks = [], {}
    with tempfile.TemporaryDirectory() as tmp_name:
        for size in SIZES:
            t0 = time.perf_counter()
            tmp = Path(tmp_name) / f"mine-{size}"
            tmp.mkdir()
            scene = ladder_world(Path(tmp_name) / f"w-{size}", seed, size)
            st = Settings(data_dir=tmp / "data", database_url=f"sqlite:///{tmp}/cat.db", store_url=f"file://{tmp}/store",
                          backbone=BACKBONE, weights_dir=get_settings().weights_dir, accept_max_loss=1e9,
                          seed=0)  # fmt: skip
            run = f"computed-{size}"
            _, cl = mined_rungs(scene, st, run, tmp, None)
            with open_catalogue(st.database_url)() as s:
                stage = dict(s.scalars(select(Run).where(Run.name == run)).one().stages).get("masks", {})
            ious = mask_ious(scene, st.data_dir / "runs" / run / "masks")
            masks[str(size)] = {"seconds": stage.get("seconds"), "computed": stage.get("computed"),
                                "refused": stage.get("refused"), "iou_median": round(float(np.median(ious)), 4),
                                "iou_p10": round(float(np.percentile(ious, 10)), 4)}  # fmt: skip
            clusters += [{"seed": seed, "px": size, **{k: v for k, v in c.items() if k != "unexplained"}} for c in cl]
            print(f"world {seed} at {size} px: {len(cl)} clusters in {time.perf_counter() - t0:.0f} s", flush=True)
    return {"clusters": clusters, "masks": masks}


def summarise(clusters: list[dict[str, Any]], oracle: dict[str, dict[str, float]]) -> dict[str, Any]:
    """Per size and pooled: each instance's best shape (rung 5) and the filter's figures under the run's rule."""
    out = {}
    for name, px in [*((f"{p} px", p) for p in SIZES), ("all", None)]:
        part = [c for c in clusters if px is None or c["px"] == px]
        keyed, orc = keyed_by_size(part, oracle)
        out[name] = {**best_shapes(keyed, orc), "instances": 6 * len(LADDER_SEEDS) * (1 if px else len(SIZES)),
                     "filter": filter_figures(keyed, orc, None)}  # fmt: skip
    return out


def best_shapes(keyed: list[dict[str, Any]], orc: dict[Any, float]) -> dict[str, Any]:
    """Each instance's best shape among the mined ``keyed`` clusters (``seed`` keys ``orc`` with the instance):
    how many instances have one, their mean F1, and the mean of each one's ratio to its oracle hull's F1."""
    best: dict[Any, float] = {}
    for c in keyed:
        if c.get("instance") is not None and c.get("f1") is not None:
            key = (c["seed"], c["instance"])
            best[key] = max(best.get(key, 0.0), c["f1"])
    ratio = float(np.mean([best[k] / orc[k] for k in best])) if best else None
    return {"instances_with_shape": len(best),
            "mean_best_f1": round(float(np.mean(list(best.values()))), 4) if best else None,
            "best_ratio_to_oracle": round(ratio, 4) if ratio is not None else None}  # fmt: skip


def write(res: dict[str, Any]) -> None:
    def f(x: Any) -> str:
        return "-" if x is None else f"{x:.3f}"

    body = ["| masks | worlds | instances with a shape | mean F1 of each one's best | its ratio to the oracle hull | "
            "shapes | accepted | precision | recall | accepted / oracle hull |",
            "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]  # fmt: skip
    for label, summary in (("the world's", res["world_masks"]), ("computed (u2net)", res["summary"])):
        for name, v in summary.items():
            fl = v["filter"]
            body.append(f"| {label} | {name} | {v['instances_with_shape']} of {v['instances']} | "
                        f"{f(v['mean_best_f1'])} | {f(v['best_ratio_to_oracle'])} | {fl['shapes']} | "
                        f"{fl['accepted']} | {f(fl['precision'])} | "
                        f"{f(fl['recall'])} | {f(fl['accepted_ratio_to_oracle'])} |")  # fmt: skip
    body += ["", "The computed masks (the masks stage of each run):", "",
             "| world | px | masks stage (s) | computed | refused | IoU with the world's, median (lowest decile) |",
             "| --- | --- | --- | --- | --- | --- |"]  # fmt: skip
    for seed, by in res["masks"].items():
        for px, m in by.items():
            body.append(f"| {seed} | {px} | {f(m['seconds'])} | {m['computed']} | {m['refused']} | "
                        f"{m['iou_median']:.3f} ({m['iou_p10']:.3f}) |")  # fmt: skip
    body += ["", "Every mined cluster with a shape, computed masks (F1 against its majority instance):", "",
             "| world | px | cluster | images | purity | instances shown | F1 | loss | cameras from |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]  # fmt: skip
    for c in res["clusters"]:
        if c.get("f1") is not None:
            body.append(f"| {c['seed']} | {c['px']} | {c['cluster']} | {c['images']} | {c['purity']} | "
                        f"{c['instances_shown']} | {c['f1']:.3f} | {c['loss']:.4f} | {c.get('camera_source')} |")
    write_profile(NAME, res, "Computed masks against the world's on the ladder's held-out worlds (issue 16)",
                  "method in its docstring", body)


def main() -> None:
    world = json.loads(WORLD_MASKS.read_text())
    if "--summary-only" in sys.argv:
        res = json.loads(Path(f"benchmarks/profiles/{NAME}.json").read_text())
    else:
        t0 = time.perf_counter()
        with mp.get_context("spawn").Pool(len(LADDER_SEEDS)) as pool:
            got = pool.map(world_rows, LADDER_SEEDS)
        res = {"machine": machine_info(), "date": time.strftime("%Y-%m-%d"),
               "seconds": round(time.perf_counter() - t0), "oracle": world["oracle"],
               "masks": {str(s): g["masks"] for s, g in zip(LADDER_SEEDS, got, strict=True)},
               "clusters": [c for g in got for c in g["clusters"]]}  # fmt: skip
    res["summary"] = summarise(res["clusters"], res["oracle"])
    res["world_masks"] = summarise(world["clusters"], world["oracle"])
    write(res)


if __name__ == "__main__":
    main()
