"""The mirror-symmetry check on held-out worlds: the filter of the full pipeline with and without it (issue 16)

``mirror_filter.py`` chose ``SHAPEMINER_ACCEPT_MAX_ASYMMETRY`` on worlds 601 and 602. Here the ladder's
held-out worlds (seeds 501 and 502, which nothing was chosen on) at 96 and 128 px are mined by the full
pipeline (rung 5 of the ladder: :func:`~miner_core.bench.ladder._mined_rungs`, the default DINOv2-initialised
backbone, the world's masks), and every mined cluster with a shape and a majority instance is scored by
:func:`~miner_core.bench.ladder.filter_figures` at the settings' defaults: the loss alone, then joined by the
symmetry check (for the clusters whose cameras came from co-part keypoints, as the mining run's rule): how
many shapes are accepted, the precision and recall as a detector of shapes with F1 >= 0.5,
the mean F1 of the accepted shapes and its ratio to the oracle hull's F1 of their instances (rung 1: the
visual hull from the true cameras and the views without an occluder). The full ladder
(``shapeminer bench --suite ladder``; 50 minutes on 2 AMD EPYC cores before the check) reports the same
figures beside every rung and for both backbones; this runs its mined rung of the default backbone only.
One torch thread per world, the two worlds in two processes. Writes
``benchmarks/profiles/mirror-filter-heldout.md`` and ``.json``.
Run: ``.venv/bin/python benchmarks/profiles/mirror_filter_heldout.py`` (``--summary-only`` rewrites the tables
from the committed ``.json``).
"""

import json
import multiprocessing as mp
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import torch

from miner_core.bench.common import machine_info
from miner_core.bench.ladder import LADDER_SEEDS, _mined_rungs, filter_figures, ladder_world
from miner_core.io.images import read_mask
from miner_core.io.meshes import load_mesh

SIZES = (96, 128)
BACKBONE = "dinov2_vits14_focus"
OUT = Path("benchmarks/profiles/mirror-filter-heldout")


def oracle_f1(scene: Any) -> dict[int, float]:
    """Rung 1 of every instance: the visual hull's F1 from the true cameras and the unoccluded views."""
    from miner_core.bench.ladder import _scored
    from miner_core.evaluation.oracle import visual_hull

    out = {}
    for inst in scene.truth.instances:
        ims = [i for i in scene.images_of(inst.id) if i.occluded_fraction == 0]
        hull = visual_hull([read_mask(scene.path(i.mask)) for i in ims], [scene.camera(i) for i in ims]).to_mesh()
        out[inst.id] = float(_scored(hull, load_mesh(scene.path(inst.mesh)))["f1"])
    return out


def world_rows(seed: int) -> dict[str, Any]:
    torch.set_num_threads(1)
    clusters, oracle = [], {}
    with tempfile.TemporaryDirectory() as tmp_name:
        for size in SIZES:
            t0 = time.perf_counter()
            scene = ladder_world(Path(tmp_name) / f"w-{size}", seed, size)
            for i, f1 in oracle_f1(scene).items():
                oracle[f"{size} {i}"] = round(f1, 4)
            _, cl = _mined_rungs(scene, BACKBONE, Path(tmp_name) / f"mine-{size}")
            clusters += [{"seed": seed, "px": size, **{k: v for k, v in c.items() if k != "unexplained"}} for c in cl]
            print(f"world {seed} at {size} px: {len(cl)} clusters in {time.perf_counter() - t0:.0f} s", flush=True)
    return {"clusters": clusters, "oracle": oracle}


def keyed_by_size(
    clusters: list[dict[str, Any]], oracle: dict[str, dict[str, float]]
) -> tuple[list[dict[str, Any]], dict[Any, float]]:
    """The profiles' clusters with ``seed`` made (seed, px), and the oracle hull F1 of each one's instance at
    its size under the key (seed, px), instance: as :func:`~miner_core.bench.ladder.filter_figures` takes them."""
    keyed = [{**c, "seed": (c["seed"], c["px"])} for c in clusters]
    orc = {(c["seed"], c["instance"]): oracle[str(c["seed"][0])][f"{c['seed'][1]} {c['instance']}"]
           for c in keyed if c.get("instance") is not None}  # fmt: skip
    return keyed, orc


def summarise(clusters: list[dict[str, Any]], oracle: dict[str, dict[str, float]]) -> dict[str, Any]:
    out = {}
    parts = [(f"{s} at {p} px", s, p) for s in LADDER_SEEDS for p in SIZES] + [("all", None, None)]
    for name, seed, px in parts:
        part = [c for c in clusters if (seed is None or c["seed"] == seed) and (px is None or c["px"] == px)]
        keyed, orc = keyed_by_size(part, oracle)
        out[name] = {"loss": filter_figures(keyed, orc, float("inf")),
                     "loss+symmetry": filter_figures(keyed, orc, None)}
    return out


def write(out: dict[str, Any]) -> None:
    info = out["machine"]
    lines = ["# The mirror-symmetry check on the ladder's held-out worlds (issue 16)", "",
             f"{out['date']} on {info['cpu']} ({info['cpus']} CPUs), torch {info['torch']}. Command: "
             "`.venv/bin/python benchmarks/profiles/mirror_filter_heldout.py` (method in its docstring; worlds "
             f"{LADDER_SEEDS[0]} and {LADDER_SEEDS[1]} at {SIZES[0]} and {SIZES[1]} px mined with {BACKBONE}; "
             f"{out['wall_seconds'] / 60:.0f} minutes).", "",
             "| worlds | rule | shapes | accepted | precision | recall | mean F1 accepted | accepted / oracle hull |",
             "| --- | --- | --- | --- | --- | --- | --- | --- |"]  # fmt: skip

    def f(x: Any) -> str:
        return "-" if x is None else f"{x:.3f}"

    for name, rules in out["summary"].items():
        for rule, v in rules.items():
            lines.append(f"| {name} | {rule} | {v['shapes']} | {v['accepted']} | {f(v['precision'])} | "
                         f"{f(v['recall'])} | {f(v['mean_f1_accepted'])} | "
                         f"{f(v['accepted_ratio_to_oracle'])} |")  # fmt: skip
    lines += ["", "Every mined cluster with a shape (F1 against its majority instance):", "",
              "| world | px | cluster | images | purity | instances shown | F1 | loss | asymmetry | cameras from |",
              "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]  # fmt: skip
    for c in out["clusters"]:
        if c.get("f1") is None:
            continue
        lines.append(f"| {c['seed']} | {c['px']} | {c['cluster']} | {c['images']} | {c['purity']} | "
                     f"{c['instances_shown']} | {c['f1']:.3f} | {c['loss']:.4f} | "
                     f"{c['mirror_asymmetry']:.4f} | {c.get('camera_source', '(not recorded)')} |")  # fmt: skip
    Path(f"{OUT}.md").write_text("\n".join(lines) + "\n")


def main() -> None:
    if "--summary-only" in sys.argv:
        out = json.loads(Path(f"{OUT}.json").read_text())
        out["summary"] = summarise(out["clusters"], out["oracle"])
        write(out)
        return
    t0 = time.perf_counter()
    with mp.get_context("spawn").Pool(len(LADDER_SEEDS)) as pool:
        got = pool.map(world_rows, LADDER_SEEDS)
    clusters = [c for g in got for c in g["clusters"]]
    oracle = {str(s): g["oracle"] for s, g in zip(LADDER_SEEDS, got, strict=True)}
    out = {"machine": machine_info(), "date": time.strftime("%Y-%m-%d"),
           "wall_seconds": round(time.perf_counter() - t0, 1), "summary": summarise(clusters, oracle),
           "oracle": oracle, "clusters": clusters}  # fmt: skip
    Path(f"{OUT}.json").write_text(json.dumps(out, indent=1))
    write(out)


if __name__ == "__main__":
    main()
