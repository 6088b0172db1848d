"""``shapeminer demo``: a synthetic world mined through the flow on the embedded defaults, then scored
against its ground truth and drawn (the flow itself runs in :mod:`flows`; this module holds what is not
Prefect: the world, the scoring and the pictures).

1. :func:`demo_world` -- N shapes x K views plus a few junk images, with masks and full truth.
2. the mining flow ``mine-folder`` over the images and the masks (:mod:`flows.mining`), then the manifest.
3. :func:`demo_report` -- NMI and per-shape F1 against the truth (:mod:`miner_core.evaluation.run_scoring`) and three
   pictures: ``clusters.png`` (a contact sheet per cluster, each image labelled with its true instance),
   ``error_vs_f1.png`` (the paper's filtering figure, with the acceptance threshold) and
   ``turntables.png`` (per shape: the true mesh, then the mined mesh turning, with its scores, then the
   first :data:`REPROJECTED` images of its cluster with the mesh's silhouette under their estimated cameras).
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import trimesh
from numpy.typing import NDArray
from PIL import Image
from scipy.spatial.transform import Rotation

from miner_core.evaluation.run_scoring import RunScore, aligned_to_truth, score_manifest
from miner_core.geometry.cameras import Camera
from miner_core.io.meshes import load_mesh
from miner_core.render.figures import label, plot_error_vs_f1, render_mesh_views, save_grid
from miner_core.synthetic.scene import Scene, load_scene
from miner_core.synthetic.world import SynthConfig, generate_world

REPROJECTED = 3
"""Images per shape in ``turntables.png`` with the reprojected silhouette."""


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


def demo_world(out: Path, shapes: int, views: int, size: int, seed: int, junk: float = 0.05,
               progress: Callable[[str, int, int], None] | None = None) -> Scene:  # fmt: skip
    """The demo's world: ``shapes`` x ``views`` object images (per-instance textures) plus ``junk``. A world
    already in ``out`` with the same configuration is reused untouched, so that a rerun resumes the run
    from the flow's cache (rewritten files would change the folder fingerprint)."""
    cfg = SynthConfig(shapes=shapes, views=views, size=size, seed=seed, junk=junk, texture_mode="per-instance")
    truth = out / "truth.json"
    if truth.is_file():
        try:
            if json.loads(truth.read_text()).get("config") == json.loads(json.dumps(asdict(cfg))):
                return load_scene(out)
        except (ValueError, OSError):
            pass  # unreadable: generate it again
    generate_world(cfg, out, progress=(lambda d, t: progress("synth", d, t)) if progress else None)
    return load_scene(out)


@dataclass
class DemoReport:
    """The scored run and where its pictures and summary are."""

    score: RunScore
    clusters_picture: Path
    error_picture: Path
    turntables_picture: Path
    summary_json: Path


def reprojections(
    manifest: dict[str, Any], cluster: int, mesh: trimesh.Trimesh, images_dir: Path, count: int = REPROJECTED
) -> list[NDArray[np.uint8]]:
    """The first ``count`` posed images of ``cluster`` in ``manifest`` (files under ``images_dir``) with the
    silhouette of its mined ``mesh`` (the mesh's own frame, as the poses) drawn over them."""
    from miner_core.render.overlay import overlay

    posed = sorted((im for im in manifest["images"] if im["cluster"] == cluster and im["pose"] is not None),
                   key=lambda im: im["file"])[:count]  # fmt: skip
    out = []
    for im in posed:
        rgb = np.asarray(Image.open(images_dir / im["file"]).convert("RGB"))
        p = im["pose"]
        out.append(label(overlay(rgb, mesh, p["R"], p["t"], p["K"]), "reprojected"))
    return out


def demo_report(
    manifest: dict[str, Any],
    scene: Scene,
    out_dir: Path,
    accept_max_loss: float,
    progress: Callable[[str, int, int], None] | None = None,
    accept_max_asymmetry: float | None = None,
) -> DemoReport:
    """Score the run of ``manifest`` against ``scene`` and draw the module's three pictures into ``out_dir``;
    the summary records the run's acceptance limits (``accept_max_asymmetry``: None when not given)."""
    score = score_manifest(manifest, scene, progress)
    truth = {Path(im.file).name: im.instance for im in scene.truth.images}
    size = scene.size
    by_cluster: dict[int | None, list[str]] = {}
    for im in manifest["images"]:
        by_cluster.setdefault(im["cluster"], []).append(im["file"])

    def tile(name: str, text: str) -> np.ndarray:
        return label(np.asarray(Image.open(scene.root / "images" / name).convert("RGB")), text)

    def inst(name: str) -> str:
        return "junk" if truth.get(name) is None else f"#{truth[name]}"

    rows = [[tile(n, f"c{k} {inst(n)}") for n in sorted(by_cluster[k])[:10]] for k in sorted(
        k for k in by_cluster if k is not None)]  # fmt: skip
    if by_cluster.get(None):
        rows.append([tile(n, f"none {inst(n)}") for n in sorted(by_cluster[None])[:10]])
    clusters_picture = save_grid(rows or [[np.zeros((size, size, 3), np.uint8)]], out_dir / "clusters.png")

    scored = [c for c in score.clusters if c.f1 is not None and c.reprojection_error is not None]
    error_picture = plot_error_vs_f1(
        [float(c.reprojection_error or 0.0) for c in scored], [float(c.f1 or 0.0) for c in scored],
        out_dir / "error_vs_f1.png", {"accept_max_loss": accept_max_loss},
        title="mined shapes: reprojection loss against F1 to the truth",
    )  # fmt: skip
    by_id = {i.id: i for i in scene.truth.instances}
    turn = []
    for c in scored:
        assert c.mesh_path is not None and c.instance is not None
        gt = load_mesh(scene.path(by_id[c.instance].mesh))
        mesh = aligned_to_truth(load_mesh(c.mesh_path), gt, score.transforms[c.cluster])
        frames = render_mesh_views(mesh, size, azimuths=(0.0, 90.0, 180.0, 270.0))
        tiles = [label(render_mesh_views(gt, size), f"truth #{c.instance}")]
        tiles += [frames[:, k * size : (k + 1) * size] for k in range(4)]
        verdict = "accepted" if c.accepted else "rejected"
        tiles[1] = label(np.ascontiguousarray(tiles[1]), f"c{c.cluster} F1 {c.f1:.2f}")
        tiles[2] = label(np.ascontiguousarray(tiles[2]), f"err {c.reprojection_error:.3f} {verdict}")
        if c.mirror_asymmetry is not None:
            tiles[3] = label(np.ascontiguousarray(tiles[3]), f"asym {c.mirror_asymmetry:.3f}")
        turn.append(tiles + reprojections(manifest, c.cluster, load_mesh(c.mesh_path), scene.root / "images"))
    turntables_picture = save_grid(turn or [[np.zeros((size, size, 3), np.uint8)]], out_dir / "turntables.png")

    summary = out_dir / "summary.json"
    limits = {"accept_max_loss": accept_max_loss, "accept_max_asymmetry": accept_max_asymmetry}
    summary.write_text(json.dumps({"run": manifest["run"], **limits, **score.to_json()}, indent=1))
    return DemoReport(score, clusters_picture, error_picture, turntables_picture, summary)
