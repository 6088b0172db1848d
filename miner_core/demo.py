"""``shapeminer demo``: what the pipeline can do today, end to end on the embedded defaults.

Today: generate a synthetic world, carve each instance's visual hull from its ground-truth cameras and
masks (the silhouette-only ceiling) and score it against the true mesh; then perturb the cameras by 10
degrees and 15 % in focal length and reconstruct with the occupancy field, once with the cameras frozen
and once bundle-adjusted (the supplementary's ablation), scored after CPD alignment; draw a picture.
Later stages (clustering, keypoints, the catalogue, the flows) replace the oracle steps as they land.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import trimesh
from PIL import Image
from scipy.spatial.transform import Rotation

from miner_core.cameras import Camera
from miner_core.image_io import read_mask
from miner_core.mesh_io import load_mesh, save_mesh
from miner_core.metrics.alignment import SimilarityTransform
from miner_core.metrics.shape import evaluate_shape, gt_normalisation
from miner_core.oracle import oracle_scene
from miner_core.recon.mesh import extract_mesh
from miner_core.recon.optimize import ReconConfig, reconstruct
from miner_core.scene import load_scene
from miner_core.synthetic.world import SynthConfig, generate_world
from miner_core.viz import label, part_colors, render_mesh_views, save_grid


def perturb_cameras(cameras: list[Camera], rng: np.random.Generator, rotation_deg: float, focal: float) -> list[Camera]:
    """Cameras with a random rotation of about ``rotation_deg`` (R' = dR R, t kept, so the world origin
    stays where it projects) and focal lengths scaled by a factor in [1 - focal, 1 + focal]."""
    out = []
    for c in cameras:
        axis = rng.normal(size=3)
        dR = Rotation.from_rotvec(axis / np.linalg.norm(axis) * np.radians(rotation_deg)).as_matrix()
        K = c.K.copy()
        k = 1.0 + rng.uniform(-focal, focal)
        K[0, 0] *= k
        K[1, 1] *= k
        out.append(Camera(R=dR @ c.R, t=c.t.copy(), K=K, width=c.width, height=c.height))
    return out


def aligned_to_truth(mesh: trimesh.Trimesh, gt: trimesh.Trimesh, T: SimilarityTransform) -> trimesh.Trimesh:
    """``mesh`` moved by the CPD similarity ``T`` found in ``gt``'s normalised frame, back in ``gt``'s frame
    (so that pictures and files show it where the truth is)."""
    center, scale = gt_normalisation(gt)
    out = mesh.copy()
    out.vertices = T.apply((np.asarray(mesh.vertices) - center) * scale) / scale + center
    return out


@dataclass
class DemoResult:
    """Rows of the summary table and where the outputs are."""

    rows: list[dict[str, Any]]
    world_dir: Path
    mesh_dir: Path
    picture: Path
    summary_json: Path
    clustering: dict[str, Any]
    clusters_picture: Path


def run_demo(
    out_dir: Path,
    shapes: int = 4,
    views: int = 8,
    size: int = 128,
    seed: int = 0,
    progress: Callable[[str, int, int], None] | None = None,
    backbone: str = "silhouette",
) -> DemoResult:
    """Run the demo into ``out_dir`` (world/, hulls/, demo.png, clusters.png, summary.json): shape
    clustering of the world's images with ``backbone`` (falling back to the stand-in, recorded), then per
    instance the visual hull and bundle adjustment from perturbed cameras."""
    world = out_dir / "world"
    generate_world(
        SynthConfig(shapes=shapes, views=views, size=size, seed=seed),
        world,
        progress=(lambda d, t: progress("synth", d, t)) if progress else None,
    )
    scene = load_scene(world)
    clustering, clusters_picture = _cluster_demo(scene, out_dir, min(5, views), seed, backbone, progress)
    oracle = oracle_scene(scene, progress=(lambda d, t: progress("visual hull", d, t)) if progress else None)
    mesh_dir = out_dir / "hulls"
    rng = np.random.default_rng(seed)
    rows, grid = [], []
    for n, o in enumerate(oracle):
        inst = scene.truth.instances[n]
        gt = load_mesh(scene.path(inst.mesh))
        hull_path = save_mesh(o.mesh, mesh_dir / f"inst_{o.instance:02d}.ply")
        ims_all = scene.images_of(o.instance)
        masks = [read_mask(scene.path(im.mask)) for im in ims_all]
        off = perturb_cameras([scene.camera(im) for im in ims_all], rng, rotation_deg=10.0, focal=0.15)
        f1_ba: dict[str, float] = {}
        ba_mesh = o.mesh
        for mode, free in (("none", False), ("all", True)):
            cfg = ReconConfig(
                iters=400, optimize_rotation=free, optimize_translation=free, optimize_focal=free, seed=seed
            )
            res = reconstruct(masks, off, cfg)
            fm = extract_mesh(res.field, masks, res.cameras)
            score = evaluate_shape(fm.mesh, gt, align=True)
            f1_ba[mode] = score.f1
            if free:
                ba_mesh = aligned_to_truth(fm.mesh, gt, score.transform)
                ba_path = save_mesh(ba_mesh, mesh_dir / f"ba_{o.instance:02d}.ply")
        rows.append(
            {
                "instance": o.instance,
                "family": o.family,
                "views": o.n_views,
                "cd": o.metrics.cd,
                "f1": o.metrics.f1,
                "f1_at": o.metrics.to_json()["f1_at"],
                "f1_perturbed_no_ba": f1_ba["none"],
                "f1_perturbed_ba": f1_ba["all"],
                "mesh": str(hull_path),
                "ba_mesh": str(ba_path),
            }
        )
        ims = ims_all[:3]
        tiles = [label(np.asarray(Image.open(scene.path(im.file)).convert("RGB")), f"#{o.instance}") for im in ims]
        tiles.append(part_colors(np.asarray(Image.open(scene.path(ims[0].part_mask)))))
        tiles.append(label(render_mesh_views(gt, size), "truth"))
        tiles.append(label(render_mesh_views(o.mesh, size), f"hull F1 {o.metrics.f1:.2f}"))
        tiles.append(label(render_mesh_views(ba_mesh, size), f"BA F1 {f1_ba['all']:.2f}"))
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
                "clustering": clustering,
            },
            indent=1,
        )
    )
    return DemoResult(rows, world, mesh_dir, picture, summary, clustering, clusters_picture)


def _cluster_demo(
    scene: Any,
    out_dir: Path,
    min_size: int,
    seed: int,
    backbone: str,
    progress: Callable[[str, int, int], None] | None,
) -> tuple[dict[str, Any], Path]:
    """Cluster the world's images (masks given), score against the instances, draw one row per cluster."""
    from miner_core.features.cluster import ClusterConfig
    from miner_core.features.grouping import group_folder
    from miner_core.metrics.clustering import clustering_scores

    g = group_folder(
        scene.root / "images",
        mask_dir=scene.root / "masks",
        backbone=backbone,
        cluster=ClusterConfig(min_size=min_size),
        seed=seed,
        progress=progress,
    )
    truth = {Path(im.file).name: im.instance for im in scene.truth.images}
    of = g.cluster_of()
    sc = clustering_scores([truth[n] for n in g.names], [of[n] for n in g.names])
    rows = []
    for k in range(g.clustering.n_clusters):
        members = [n for n in g.names if of[n] == k][:8]
        rows.append(
            [
                label(np.asarray(Image.open(scene.root / "images" / n).convert("RGB")), f"c{k} #{truth[n]}")
                for n in members
            ]
        )
    picture = save_grid(rows or [[np.zeros((scene.size, scene.size, 3), np.uint8)]], out_dir / "clusters.png")
    info = {
        "backbone": g.backbone,
        "fallbacks": [f.__dict__ for f in g.fallbacks],
        "threshold": g.clustering.threshold,
        "clusters": g.clustering.n_clusters,
        "clustered": int((g.clustering.labels >= 0).sum()),
        "images": len(g.names),
        "nmi": sc.nmi,
        "ari": sc.ari,
        "purity": sc.purity,
        "cluster_of": of,
    }
    return info, picture
