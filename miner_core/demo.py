"""``shapeminer demo``: what the pipeline can do today, end to end on the embedded defaults.

Today (foundation): generate a synthetic world, carve each instance's visual hull from its ground-truth
cameras and masks (the silhouette-only ceiling), score it against the true mesh, check that the CPD
alignment undoes a random similarity applied to the hull, and draw a picture. Later stages (clustering,
keypoints, factorization, bundle adjustment, the catalogue) replace the oracle steps as they land.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image
from scipy.spatial.transform import Rotation

from miner_core.mesh_io import load_mesh, save_mesh
from miner_core.metrics.shape import evaluate_shape
from miner_core.oracle import oracle_scene
from miner_core.scene import load_scene
from miner_core.synthetic.world import SynthConfig, generate_world
from miner_core.viz import label, part_colors, render_mesh_views, save_grid


@dataclass
class DemoResult:
    """Rows of the summary table and where the outputs are."""

    rows: list[dict[str, Any]]
    world_dir: Path
    mesh_dir: Path
    picture: Path
    summary_json: Path


def run_demo(
    out_dir: Path,
    shapes: int = 4,
    views: int = 8,
    size: int = 128,
    seed: int = 0,
    progress: Callable[[str, int, int], None] | None = None,
) -> DemoResult:
    """Run the demo into ``out_dir`` (world/, hulls/, demo.png, summary.json)."""
    world = out_dir / "world"
    generate_world(
        SynthConfig(shapes=shapes, views=views, size=size, seed=seed),
        world,
        progress=(lambda d, t: progress("synth", d, t)) if progress else None,
    )
    scene = load_scene(world)
    oracle = oracle_scene(scene, progress=(lambda d, t: progress("visual hull", d, t)) if progress else None)
    mesh_dir = out_dir / "hulls"
    rng = np.random.default_rng(seed)
    rows, grid = [], []
    for n, o in enumerate(oracle):
        inst = scene.truth.instances[n]
        gt = load_mesh(scene.path(inst.mesh))
        hull_path = save_mesh(o.mesh, mesh_dir / f"inst_{o.instance:02d}.ply")
        moved = o.mesh.copy()
        T = np.eye(4)
        T[:3, :3] = Rotation.random(random_state=int(rng.integers(1 << 31))).as_matrix() * rng.uniform(0.5, 2.0)
        T[:3, 3] = rng.uniform(-1, 1, 3)
        moved.apply_transform(T)
        aligned = evaluate_shape(moved, gt, align=True)
        rows.append(
            {
                "instance": o.instance,
                "family": o.family,
                "views": o.n_views,
                "cd": o.metrics.cd,
                "f1": o.metrics.f1,
                "f1_at": o.metrics.to_json()["f1_at"],
                "recall_at": o.metrics.to_json()["recall_at"],
                "f1_after_random_similarity_and_cpd": aligned.f1,
                "mesh": str(hull_path),
            }
        )
        ims = scene.images_of(o.instance)[:3]
        tiles = [label(np.asarray(Image.open(scene.path(im.file)).convert("RGB")), f"#{o.instance}") for im in ims]
        tiles.append(part_colors(np.asarray(Image.open(scene.path(ims[0].part_mask)))))
        tiles.append(label(render_mesh_views(gt, size), "truth"))
        tiles.append(label(render_mesh_views(o.mesh, size), f"hull F1 {o.metrics.f1:.2f}"))
        grid.append(tiles)
        if progress:
            progress("score", n + 1, len(oracle))
    picture = save_grid(grid, out_dir / "demo.png")
    summary = out_dir / "summary.json"
    summary.write_text(
        json.dumps(
            {
                "world": str(world),
                "instances": rows,
                "mean_f1": float(np.mean([r["f1"] for r in rows])),
                "mean_cd": float(np.mean([r["cd"] for r in rows])),
            },
            indent=1,
        )
    )
    return DemoResult(rows, world, mesh_dir, picture, summary)
