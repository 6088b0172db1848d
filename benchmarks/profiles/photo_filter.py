"""Do a mined shape's colours tell a right reconstruction from a wrong one? Photo-consistency as a filter cue (issue 16)

The reprojection filter sees only silhouettes, which wrong cameras explain as well as the right ones
(``coherence-anneal.md``). Where a cluster's views show one texture, the mined mesh rendered under the
mined cameras should give each of its faces one colour in every view that sees it, if the mesh and the
cameras are right. The score of a shape: its mesh rasterised into each posed view of its cluster
(:func:`miner_core.render.rasterize.rasterize`), the chromaticity (r, g) / (r + g + b) of each visible pixel
inside the mask eroded by 1 px (the world's white Lambert light does not change it) averaged per face and
view; per face seen by 2 views or more, the root-mean-square deviation of its views' means from their mean;
the pixel-weighted mean over the faces, divided by the spread of the cluster's chromaticities over all mask
pixels (1: no better than colours drawn at random from the cluster; lower: the views agree). The same for
the true mesh under the true cameras of the same images gives each cluster's attainable level.

Worlds: the ladder's configuration (96 px, mixed textures, occluders, watermarks, junk), seeds 701 and 702,
mined with the defaults (DINOv2 backbone, the world's masks) by ``/tmp``-kept runs of
``miner_core.pipeline.mining.mine_sequential``; the clusters' F1 by ``score_manifest``. Nothing is chosen
here. Writes ``benchmarks/profiles/photo-filter.md`` and ``.json``.
Run: ``OMP_NUM_THREADS=1 .venv/bin/python benchmarks/profiles/photo_filter.py`` (mines first, about 20 minutes).
"""

import json
import multiprocessing as mp
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import trimesh
from photo_consistency import chromaticity

from miner_core.bench.common import machine_info
from miner_core.geometry.cameras import Camera
from miner_core.io.images import read_mask, read_rgb
from miner_core.io.meshes import load_mesh
from miner_core.render.rasterize import rasterize

SEEDS = (701, 702)
SIZE = 96
BASE = Path("/tmp/pf")


def photo_ratio(
    mesh: trimesh.Trimesh, images: list[np.ndarray], masks: list[np.ndarray], cams: list[Camera]
) -> dict[str, float]:
    """The module docstring's score of ``mesh`` under ``cams``, and the mesh's silhouette IoU (a frame check)."""
    V, F = np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces, np.int64)
    sums = np.zeros((len(cams), len(F), 2))
    counts = np.zeros((len(cams), len(F)))
    ious = []
    for k, (img, m, c) in enumerate(zip(images, masks, cams, strict=True)):
        r = rasterize(V, F, c)
        hit = r.face >= 0
        ious.append((hit & m).sum() / max((hit | m).sum(), 1))
        sel = hit & (cv2.erode(m.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0)
        np.add.at(sums[k], r.face[sel], chromaticity(img)[sel])
        np.add.at(counts[k], r.face[sel], 1)
    seen = counts > 0
    use = seen.sum(0) >= 2
    pooled = np.concatenate([chromaticity(im)[m] for im, m in zip(images, masks, strict=True)])
    spread = float(np.sqrt(((pooled - pooled.mean(0)) ** 2).sum(1).mean()))
    if not use.any():
        return {"ratio": float("nan"), "faces_seen_twice": 0.0, "iou": round(float(np.mean(ious)), 3)}
    means = np.where(seen[..., None], sums / np.maximum(counts, 1)[..., None], np.nan)[:, use]
    dev = np.sqrt(np.nanmean(((means - np.nanmean(means, axis=0)) ** 2).sum(-1), axis=0))
    w = counts[:, use].sum(0)
    return {
        "ratio": round(float((dev * w).sum() / w.sum() / spread), 4),
        "faces_seen_twice": round(float(use.mean()), 3),
        "iou": round(float(np.mean(ious)), 3),
    }


def mine(seed: int) -> None:
    """Mine world ``seed`` into :data:`BASE`/seed, keeping the run, its manifest and the clusters' scores."""
    import torch

    from miner_core.bench.ladder import ladder_world
    from miner_core.evaluation.run_scoring import score_manifest
    from miner_core.pipeline.mining import export_manifest, mine_sequential
    from miner_core.settings import Settings, get_settings

    torch.set_num_threads(1)
    base = BASE / str(seed)
    if (base / "scores.json").exists():
        return
    scene = ladder_world(base / "w", seed, SIZE)
    st = Settings(
        data_dir=base / "data",
        database_url=f"sqlite:///{base}/cat.db",
        store_url=f"file://{base}/store",
        weights_dir=get_settings().weights_dir,
        accept_max_loss=1e9,
        seed=0,
    )
    mine_sequential(scene.root / "images", scene.root / "masks", f"pf-{seed}", st, min_size=5)
    man = export_manifest(st.database_url, st.store_url, f"pf-{seed}", base / "manifest.json")
    scores = [asdict(c) for c in score_manifest(man, scene).clusters]
    (base / "scores.json").write_text(json.dumps(scores, indent=1, default=str))


def world_rows(seed: int) -> list[dict[str, Any]]:
    from miner_core.synthetic.scene import load_scene

    mine(seed)
    base = BASE / str(seed)
    scene = load_scene(base / "w")
    truth = {Path(im.file).name: im for im in scene.truth.images}
    modes = {i.id: i.texture_mode for i in scene.truth.instances}
    rows = []
    for c in json.loads((base / "scores.json").read_text()):
        out = base / "data" / "runs" / f"pf-{seed}" / "clusters" / f"{c['cluster']:03d}" / "out"
        if c["mesh_path"] is None or not (out / "mesh.ply").exists():
            continue
        posed = json.loads((out / "cameras.json").read_text())["images"]  # the mesh's frame (the filed GLB's is glTF's)
        files = [f"{im['file']}.jpg" for im in posed]
        images = [read_rgb(scene.root / "images" / f) for f in files]
        masks = [read_mask(scene.root / "masks" / f"{Path(f).stem}.png") for f in files]
        cams = [
            Camera(R=np.asarray(im["R"]), t=np.asarray(im["t"]), K=np.asarray(im["K"]), width=SIZE, height=SIZE)
            for im in posed
        ]
        row = {
            "seed": seed,
            "cluster": c["cluster"],
            "instance": c["instance"],
            "family": c["family"],
            "texture": modes.get(c["instance"]),
            "purity": c["purity"],
            "views": len(posed),
            "f1": c["f1"],
            "loss": c["reprojection_error"],
            "mined": photo_ratio(load_mesh(out / "mesh.ply"), images, masks, cams),
        }
        mine_ = [
            (f, im, m) for f, im, m in zip(files, images, masks, strict=True) if truth[f].instance == c["instance"]
        ]
        if c["instance"] is not None and len(mine_) >= 2:
            inst = next(i for i in scene.truth.instances if i.id == c["instance"])
            row["truth"] = photo_ratio(
                load_mesh(scene.path(inst.mesh)),
                [x[1] for x in mine_],
                [x[2] for x in mine_],
                [scene.camera(truth[x[0]]) for x in mine_],
            )
        print(row, flush=True)
        rows.append(row)
    return rows


def main() -> None:
    t0 = time.perf_counter()
    with mp.get_context("spawn").Pool(len(SEEDS)) as pool:
        rows = [r for rs in pool.map(world_rows, SEEDS) for r in rs]
    info = machine_info()
    out = {"machine": info, "seeds": SEEDS, "wall_seconds": round(time.perf_counter() - t0, 1), "rows": rows}
    Path("benchmarks/profiles/photo-filter.json").write_text(json.dumps(out, indent=1))
    lines = [
        "# Photo-consistency of the mined shapes under their own cameras (issue 16)",
        "",
        f"{time.strftime('%Y-%m-%d')} on {info['cpu']} ({info['cpus']} CPUs), torch {info['torch']}. Command: "
        "`OMP_NUM_THREADS=1 .venv/bin/python benchmarks/profiles/photo_filter.py` (method in its docstring; "
        f"worlds {SEEDS[0]} and {SEEDS[1]} at {SIZE} px; the scoring {out['wall_seconds'] / 60:.0f} minutes, "
        f"after a mining run of both worlds kept in {BASE}: 12 minutes on 2026-12-25).",
        "",
        "Ratio: the faces' chromaticity deviation over the views, over the cluster's spread (1: random). "
        "IoU: the mesh's silhouettes against the masks under the same cameras (the report's 1 - IoU).",
        "",
        "| world | cluster | majority texture | purity | views | F1 | loss | mined: ratio, IoU | truth: ratio |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for r in rows:
        t = r.get("truth", {}).get("ratio")
        lines.append(
            f"| {r['seed']} | {r['cluster']} {r['family']} | {r['texture']} | {r['purity']:.2f} | {r['views']} | "
            f"{r['f1']:.3f} | {r['loss']:.3f} | {r['mined']['ratio']:.3f}, {r['mined']['iou']:.2f} | "
            f"{'-' if t is None else f'{t:.3f}'} |"
        )
    Path("benchmarks/profiles/photo-filter.md").write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
