"""The ``concurrency`` suite: reconstruction workers sharing one machine (how many at once pay off)."""

from __future__ import annotations

import tempfile
import time
from pathlib import Path
from typing import Any


def bench_concurrency(shapes: int = 8, views: int = 8, size: int = 64, iters: int = 300) -> dict[str, Any]:
    """Wall time of a run's reconstruction stage on this machine for several (reconstructions at once, torch
    threads each) -- one at a time, the rule of :mod:`miner_core.recon.resources`, and all at once with torch's
    default threads (what the thread pool did before the rule) -- on a held-out world (seed 212), clusters
    from the truth, the pipeline's reconstruction (``reconstruct_one``) on a thread pool as Prefect's
    ``ThreadPoolTaskRunner`` runs it."""
    import concurrent.futures

    import torch

    from miner_core.features.backbones import resolve_backbone
    from miner_core.pipeline.mining import reconstruct_one
    from miner_core.recon.resources import available_cores, recon_plan
    from miner_core.settings import Settings
    from miner_core.synthetic.scene import load_scene
    from miner_core.synthetic.world import SynthConfig, generate_world

    tmp = Path(tempfile.mkdtemp(prefix="shapeminer-concurrency-"))
    generate_world(SynthConfig(shapes=shapes, views=views, size=size, seed=212, junk=0.0), tmp / "world")
    scene = load_scene(tmp / "world")
    clusters = {inst.id: [Path(im.file).name for im in scene.images_of(inst.id)] for inst in scene.truth.instances}
    st = Settings(data_dir=tmp / "data", backbone="silhouette", device="cpu")
    rb = resolve_backbone("silhouette", None, st.weights_dir, "cpu")
    cores = available_cores()
    default_threads = torch.get_num_threads()
    rule = recon_plan(len(clusters), cores)
    configs = [("one at a time", 1, cores), ("rule", rule.workers, rule.torch_threads),
               ("all at once, default threads", len(clusters), default_threads)]  # fmt: skip
    rows = []
    for label, workers, threads in configs:
        torch.set_num_threads(threads)
        t0 = time.perf_counter()
        with concurrent.futures.ThreadPoolExecutor(max_workers=workers) as pool:
            futs = [pool.submit(reconstruct_one, tmp / f"run-{workers}-{threads}", cid, files, tmp / "world" / "images",
                                tmp / "world" / "masks", st, iters, rb) for cid, files in clusters.items()]  # fmt: skip
            results = [f.result() for f in futs]
        wall = time.perf_counter() - t0
        losses = [r["report"]["cluster"]["reprojection_loss"] for r in results if "report" in r]
        mean_loss = round(float(sum(losses) / max(len(losses), 1)), 4)
        rows.append({"config": label, "workers": workers, "torch_threads": threads, "wall_s": round(wall, 2),
                     "first_done_s": round(min(r["seconds"] for r in results), 2), "mean_loss": mean_loss,
                     "failed": len(results) - len(losses)})  # fmt: skip
    torch.set_num_threads(default_threads)
    by = {r["config"]: r["wall_s"] for r in rows}
    return {
        "summary": {
            "cores": cores,
            "clusters": len(clusters),
            "rule": f"{rule.workers} at once x {rule.torch_threads} threads",
            "wall_s": by,
            "rule_vs_all_at_once": round(by["rule"] / by["all at once, default threads"], 3),
            "rule_vs_one_at_a_time": round(by["rule"] / by["one at a time"], 3),
        },
        "instances": rows,
        "world": {"seed": 212, "shapes": shapes, "views": views, "size": size, "iters": iters},
    }
