"""The ``ladder`` suite (issue 16): where the quality is lost between the truth and the full pipeline.

On held-out pipeline worlds (seeds :data:`LADDER_SEEDS`, which no test, demo or bench tunes on; mixed
textures, occluders, watermarks and junk images), each rung changes one thing from the one above it:

1. ``oracle``: the visual hull from the true cameras and the masks of the views without an occluder (the
   truth's ``occluded_fraction``; a hard hull loses what any one occluded mask misses);
2. ``true_cameras``: the occupancy field fitted with the true cameras, frozen;
3. ``oracle_keypoints``: the true cluster, cameras from the corrupted oracle keypoints of the geometry bench
   (:func:`miner_core.bench.common.search_inputs`), then the pipeline's pose search and bundle adjustment;
4. ``copart:<backbone>``: the true cluster, co-part keypoints from the backbone, then the pipeline's
   camera stages (:func:`~miner_core.recon.cluster_reconstruction.reconstruct_cluster`);
5. ``mined:<backbone>``: the full pipeline (:func:`~miner_core.pipeline.mining.mine_sequential` with the
   world's masks): every instance is scored by the best shape of the clusters whose majority it is, and each
   cluster records how many instances its images show (over-merging).

Every rung's mesh is scored the same way, F1@0.05 and CD after CPD alignment to the true mesh
(:func:`~miner_core.metrics.shape.evaluate_shape`), beside the median rotation error of its cameras
(after a global rotation; none for the hull and the true cameras) and its mean per-image reprojection loss
(the rendered silhouette's BCE against the masks; none for the hull). Per mined backbone, the acceptance rule
at the settings' defaults over every mined cluster (:func:`filter_figures`: the loss alone, and joined by the
mirror-symmetry check of :mod:`miner_core.recon.symmetry`): its precision and recall as a detector of good
shapes and the mean F1 of the accepted ones against the oracle hull's. The suite writes the table,
``benchmarks/ladder.png`` (F1 per rung, one line per shape) and ``benchmarks/ladder-turntables.png``
(the first shapes at every rung beside the truth).
"""

from __future__ import annotations

import logging
import os
import tempfile
import time
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np
import trimesh
from numpy.typing import NDArray

from miner_core.bench.common import peak_rss_mib, search_inputs
from miner_core.evaluation.run_scoring import aligned_to_truth
from miner_core.geometry.cameras import Camera
from miner_core.io.images import read_mask
from miner_core.io.meshes import load_mesh
from miner_core.metrics.cameras import rotation_errors
from miner_core.metrics.shape import evaluate_shape
from miner_core.synthetic.scene import Scene, load_scene
from miner_core.synthetic.world import SynthConfig, generate_world

LADDER_SEEDS = (501, 502)
"""Held-out worlds: no test, demo or benchmark chooses anything on these seeds."""
LADDER_BACKBONES = ("silhouette", "dinov2_vits14_focus")
LADDER_SIZES = (96, 128)
"""The demo's image size and the benches'."""
TURNTABLE_SHAPES = 3

Rung = dict[str, Any]
log = logging.getLogger(__name__)


def ladder_world(root: Path, seed: int, size: int, shapes: int = 6, views: int = 10) -> Scene:
    """A pipeline world: ``shapes`` x ``views`` images of ``size`` px with mixed textures, 15 % occluders,
    10 % watermarks and 5 % junk images (as the threshold bench's worlds)."""
    cfg = SynthConfig(shapes=shapes, views=views, size=size, seed=seed, texture_mode="mixed", junk=0.05,
                      occluders=0.15, watermarks=0.1)  # fmt: skip
    generate_world(cfg, root)
    return load_scene(root)


def _scored(mesh: trimesh.Trimesh | None, gt: trimesh.Trimesh, **extra: Any) -> Rung:
    """F1 and CD of ``mesh`` after CPD alignment to ``gt`` (None for both without a mesh), with ``extra``;
    ``mesh`` is the aligned mesh in ``gt``'s frame, for the pictures."""
    if mesh is None:
        return {"f1": None, "cd": None, **extra}
    m = evaluate_shape(mesh, gt, align=True)
    return {"f1": float(m.f1), "cd": float(m.cd), **extra, "mesh": aligned_to_truth(mesh, gt, m.transform)}


def _rotation_error(cameras: list[Camera], truth: list[Camera]) -> float:
    """Median rotation error (degrees) of ``cameras`` against ``truth`` after one global rotation."""
    est, gt = np.stack([c.R for c in cameras]), np.stack([c.R for c in truth])
    return float(rotation_errors(est, gt, allow_reflection=False).median_deg)


def _agreement(masks: list[NDArray[np.bool_]], cams: list[Camera]) -> dict[str, Any]:
    """The views' agreement under ``cams`` (:func:`~miner_core.recon.agreement.view_agreement`, the field's
    bound): the share of views that disagree, the median unexplained share of a mask and each view's; empty under 3
    views."""
    from miner_core.recon.agreement import view_agreement
    from miner_core.recon.optimize import object_radius

    if len(masks) < 3:
        return {}
    ag = view_agreement(masks, cams, 1.4 * object_radius(masks, cams))
    return {"views_disagreeing": ag.fraction_disagreeing, "unexplained_median": ag.median_unexplained,
            "unexplained": [round(float(u), 4) for u in ag.unexplained]}  # fmt: skip


def _field_rungs(
    masks: list[NDArray[np.bool_]], cams: list[Camera], gt: trimesh.Trimesh, unoccluded: list[bool] | None = None
) -> dict[str, Rung]:
    """Rungs 1 and 2: the visual hull from the views the truth says are ``unoccluded`` (all when None; a
    hard hull loses every part that one occluded mask misses, ``f1_all_views`` records it with all of them),
    and the field fitted with the true cameras, frozen, on every view."""
    from miner_core.evaluation.oracle import visual_hull
    from miner_core.recon.mesh import extract_mesh
    from miner_core.recon.optimize import ReconConfig, reconstruct
    from miner_core.recon.score import reprojection_error

    keep = [k for k in range(len(masks)) if unoccluded is None or unoccluded[k]]
    hull = visual_hull([masks[k] for k in keep], [cams[k] for k in keep]).to_mesh()
    oracle = _scored(hull, gt, views=len(keep))
    if len(keep) < len(masks):
        oracle["f1_all_views"] = _scored(visual_hull(masks, cams).to_mesh(), gt)["f1"]
    frozen = ReconConfig(optimize_rotation=False, optimize_translation=False, optimize_focal=False)
    res = reconstruct(masks, cams, frozen)
    fm = extract_mesh(res.field, masks, res.cameras)
    loss = reprojection_error(res.field, masks, res.cameras, fm.ious).cluster_loss
    return {"oracle": oracle, "true_cameras": _scored(fm.mesh, gt, loss=loss, **_agreement(masks, cams))}


def _oracle_keypoint_rung(
    scene: Scene, inst: Any, cams: list[Camera], gt: trimesh.Trimesh, cfg: Any = None
) -> Rung:
    """Rung 3: cameras from the corrupted oracle keypoints, the pose search and bundle adjustment (``cfg``:
    a :class:`~miner_core.recon.optimize.ReconConfig`, the defaults when None)."""
    from miner_core.recon.mesh import extract_mesh
    from miner_core.recon.optimize import ReconConfig
    from miner_core.recon.pose_search import search_poses
    from miner_core.recon.score import reprojection_error

    inp = search_inputs(scene, inst)
    if "error" in inp:
        return {**_scored(None, gt), "error": inp["error"]}
    ms = inp["masks"]
    best = search_poses(ms, inp["twins"], inp["W"], inp["fact"].inliers, cfg or ReconConfig()).best
    res = best.result
    fm = extract_mesh(res.field, ms, res.cameras)
    loss = reprojection_error(res.field, ms, res.cameras, fm.ious, loss=best.image_losses).cluster_loss
    rot = _rotation_error(res.cameras, [cams[k] for k in inp["keep"]])
    return _scored(fm.mesh, gt, loss=loss, rotation_error_deg=rot, **_agreement(ms, res.cameras))


def _cluster_folder(scene: Scene, files: list[str], dest: Path) -> Path:
    """``dest/images`` and ``dest/masks`` linking the world's files ``files`` (image names); returns images."""
    for sub, src in (("images", scene.root / "images"), ("masks", scene.root / "masks")):
        (dest / sub).mkdir(parents=True, exist_ok=False)
        for f in files:
            name = f if sub == "images" else Path(f).stem + ".png"
            os.symlink((src / name).resolve(), dest / sub / name)
    return dest / "images"


def _copart_rung(scene: Scene, inst: Any, backbone: Any, folder: Path, gt: trimesh.Trimesh) -> Rung:
    """Rung 4: the true cluster's images (linked under the new ``folder``), co-part keypoints from
    ``backbone``, the pipeline's camera stages."""
    from miner_core.errors import ShapeMinerError
    from miner_core.recon.cluster_reconstruction import reconstruct_cluster
    from miner_core.recon.optimize import ReconConfig

    ims = scene.images_of(inst.id)
    images = _cluster_folder(scene, [Path(i.file).name for i in ims], folder)
    try:
        out = reconstruct_cluster(images, images.parent / "out", ReconConfig(), backbone=backbone)
    except ShapeMinerError as e:
        return {**_scored(None, gt), "error": str(e)}
    mesh = load_mesh(out.mesh_ply)
    truth = {Path(i.file).stem: scene.camera(i) for i in ims}
    used = [s.file for s in out.report.images]
    est = [_camera(e, scene.size) for e in _cameras_json(out.cameras_json)]
    rot = _rotation_error(est, [truth[s] for s in used])
    extra = {"loss": out.report.cluster.reprojection_loss, "rotation_error_deg": rot, "views_used": len(used),
             "mirror_asymmetry": out.report.cluster.mirror_asymmetry,
             **_agreement([read_mask(scene.root / "masks" / f"{s}.png") for s in used], est)}  # fmt: skip
    return _scored(mesh, gt, **extra)


def _camera(entry: dict[str, Any], size: int) -> Camera:
    """A camera of a cameras file or a manifest pose (``R``, ``t``, ``K``) for a ``size`` px square image."""
    R, t, K = (np.asarray(entry[k], dtype=np.float64) for k in ("R", "t", "K"))
    return Camera(R=R, t=t, K=K, width=size, height=size)


def _cameras_json(path: Path) -> list[dict[str, Any]]:
    import json

    images: list[dict[str, Any]] = json.loads(path.read_text())["images"]
    return images


def _mined_rungs(scene: Scene, backbone: str, tmp: Path) -> tuple[dict[int, Rung], list[dict[str, Any]]]:
    """Rung 5 for every instance (the best-F1 shape among the clusters whose majority it is) and each mined
    cluster's size, purity and the number of instances its images show: :func:`mined_rungs` with the world's
    masks."""
    from miner_core.settings import Settings, get_settings

    here = get_settings()
    st = Settings(data_dir=tmp / f"data-{backbone}", database_url=f"sqlite:///{tmp}/cat-{backbone}.db",
                  store_url=f"file://{tmp}/store-{backbone}", backbone=backbone, weights_dir=here.weights_dir,
                  accept_max_loss=1e9, seed=0)  # fmt: skip
    return mined_rungs(scene, st, f"ladder-{backbone}", tmp, scene.root / "masks")


def mined_rungs(
    scene: Scene, st: Any, run: str, tmp: Path, masks_dir: Path | None
) -> tuple[dict[int, Rung], list[dict[str, Any]]]:
    """:func:`_mined_rungs` for the mining run ``run`` of ``scene``'s images under settings ``st``, with the masks
    of ``masks_dir`` (None: the run's masks stage makes them); the agreement is measured on the world's masks."""
    from miner_core.evaluation.run_scoring import score_manifest
    from miner_core.pipeline.mining import camera_sources, export_manifest, mine_sequential

    mine_sequential(scene.root / "images", masks_dir, run, st, min_size=5)
    manifest = export_manifest(st.database_url, st.store_url, run, tmp / f"manifest-{run}.json")
    score = score_manifest(manifest, scene)
    sources = camera_sources(st.data_dir, run)
    truth = {Path(im.file).name: im for im in scene.truth.images}
    per: dict[int, Rung] = {}
    clusters = []
    for c in score.clusters:
        ims = [im for im in manifest["images"] if im["cluster"] == c.cluster]
        shown = Counter(truth[im["file"]].instance for im in ims if truth[im["file"]].instance is not None)
        posed = [im for im in ims if im["pose"] is not None]
        agree = _agreement([read_mask(scene.root / "masks" / f"{Path(im['file']).stem}.png") for im in posed],
                           [_camera(im["pose"], scene.size) for im in posed])  # fmt: skip
        clusters.append({"cluster": c.cluster, "images": c.size, "purity": round(c.purity, 3), "instance": c.instance,
                         "instances_shown": len(shown), "f1": c.f1, "loss": c.reprojection_error,
                         "mirror_asymmetry": c.mirror_asymmetry, "camera_source": sources.get(c.cluster),
                         **agree})  # fmt: skip
        if c.instance is None or c.f1 is None or (c.instance in per and per[c.instance]["f1"] >= c.f1):
            continue
        mine = [im for im in ims if im["pose"] is not None and truth[im["file"]].instance == c.instance]
        est = [_camera(im["pose"], scene.size) for im in mine]
        rot = _rotation_error(est, [scene.camera(truth[im["file"]]) for im in mine]) if len(mine) >= 2 else None
        mesh = _aligned(c.mesh_path, scene, c.instance, score.transforms.get(c.cluster))
        per[c.instance] = {"f1": c.f1, "cd": c.cd, "loss": c.reprojection_error, "rotation_error_deg": rot,
                           "mirror_asymmetry": c.mirror_asymmetry,
                           "purity": round(c.purity, 3), "instances_shown": len(shown), "mesh": mesh,
                           **agree}  # fmt: skip
    return per, clusters


def _aligned(mesh_path: str | None, scene: Scene, instance: int, T: Any) -> trimesh.Trimesh | None:
    """The mined mesh at ``mesh_path`` moved onto the truth of ``instance`` by its scoring alignment ``T``."""
    if mesh_path is None or T is None:
        return None
    inst = next(i for i in scene.truth.instances if i.id == instance)
    return aligned_to_truth(load_mesh(mesh_path), load_mesh(scene.path(inst.mesh)), T)


RUNGS = (
    ["oracle", "true_cameras", "oracle_keypoints"]
    + [f"copart:{b}" for b in LADDER_BACKBONES]
    + [f"mined:{b}" for b in LADDER_BACKBONES]
)


def _instance_rungs(scene: Scene, inst: Any, backbones: dict[str, Any], tmp: Path) -> dict[str, Rung]:
    """Rungs 1 to 4 of one instance."""
    ims = scene.images_of(inst.id)
    gt = load_mesh(scene.path(inst.mesh))
    masks = [read_mask(scene.path(i.mask)) for i in ims]
    cams = [scene.camera(i) for i in ims]
    rungs = _field_rungs(masks, cams, gt, [i.occluded_fraction == 0 for i in ims])
    rungs["oracle_keypoints"] = _oracle_keypoint_rung(scene, inst, cams, gt)
    for name, bb in backbones.items():
        folder = tmp / f"copart-{scene.root.name}-{inst.id}-{name}"
        rungs[f"copart:{name}"] = _copart_rung(scene, inst, bb, folder, gt)
    return rungs


def _turntables(scene: Scene, rows: list[dict[str, Any]], meshes: dict[tuple[int, str], Any], path: Path) -> Path:
    """The first :data:`TURNTABLE_SHAPES` shapes: the truth, then each rung's mesh (blank where none)."""
    from miner_core.render.figures import label, render_mesh_views, save_grid

    size = max(scene.size, 96)
    grid = []
    for r in rows[:TURNTABLE_SHAPES]:
        inst = next(i for i in scene.truth.instances if i.id == r["instance"])
        tiles = [label(render_mesh_views(load_mesh(scene.path(inst.mesh)), size), f"truth {inst.family}")]
        for rung in RUNGS:
            mesh = meshes.get((r["instance"], rung))
            tile = render_mesh_views(mesh, size) if mesh is not None else np.zeros((size, size, 3), np.uint8)
            tiles.append(label(tile, rung.replace("dinov2_vits14_focus", "dinov2")))
        grid.append(tiles)
    return save_grid(grid, path)


def _plot(rows: list[dict[str, Any]], path: Path) -> Path:
    """F1 per rung, one line per shape, one panel per image size."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sizes = sorted({r["px"] for r in rows})
    fig, axes = plt.subplots(1, len(sizes), figsize=(7 * len(sizes), 4.5), squeeze=False, sharey=True)
    xs = np.arange(len(RUNGS))
    for ax, size in zip(axes[0], sizes, strict=True):
        at = [r for r in rows if r["px"] == size]
        f1 = np.array([[np.nan if r[k]["f1"] is None else r[k]["f1"] for k in RUNGS] for r in at], dtype=float)
        for r, ys in zip(at, f1, strict=True):
            ax.plot(xs, ys, marker="o", alpha=0.6, label=f"#{r['instance']} {r['family']}")
        ax.plot(xs, np.nanmean(f1, axis=0), color="black", linewidth=3, label="mean")
        ax.set_xticks(xs, [k.replace("dinov2_vits14_focus", "dinov2") for k in RUNGS], rotation=25)
        ax.set_ylim(0, 1)
        ax.set_title(f"{size} px")
        ax.legend(fontsize=7, ncol=2)
    axes[0][0].set_ylabel("F1@0.05 (after CPD)")
    fig.suptitle("the attribution ladder: each rung changes one thing")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _stat(fn: Any, xs: list[float]) -> float | None:
    """``fn`` (a numpy reduction) of ``xs`` as a float; None when ``xs`` is empty."""
    return float(fn(xs)) if xs else None


def _summary(rows: list[dict[str, Any]], clusters: list[dict[str, Any]]) -> dict[str, Any]:
    """Per rung: the mean and spread of F1, the mean ratio to the oracle hull's F1, the median rotation
    error and reprojection loss; per mined backbone, instances shown per cluster."""
    out: dict[str, Any] = {"shapes": len(rows)}
    for k in RUNGS:
        f1 = [r[k]["f1"] for r in rows if r[k]["f1"] is not None]
        ratio = [r[k]["f1"] / r["oracle"]["f1"] for r in rows if r[k]["f1"] is not None and r["oracle"]["f1"]]
        rot = [r[k]["rotation_error_deg"] for r in rows if r[k].get("rotation_error_deg") is not None]
        loss = [r[k]["loss"] for r in rows if r[k].get("loss") is not None]
        cd = [r[k]["cd"] for r in rows if r[k]["cd"] is not None]
        dis = [r[k]["views_disagreeing"] for r in rows if r[k].get("views_disagreeing") is not None]
        out[k] = {
            "f1_mean": _stat(np.mean, f1),
            "f1_std": _stat(np.std, f1),
            "cd_mean": _stat(np.mean, cd),
            "scored": len(f1),
            "ratio_to_oracle_mean": _stat(np.mean, ratio),
            "rotation_error_median_deg": _stat(np.median, rot),
            "loss_median": _stat(np.median, loss),
            "views_disagreeing_mean": _stat(np.mean, dis),
        }
    oracle = {(r.get("seed"), r.get("instance")): r["oracle"]["f1"] for r in rows}
    for b in LADDER_BACKBONES:
        mined = [c for c in clusters if c["backbone"] == b]
        out[f"mined:{b}"]["clusters"] = len(mined)
        out[f"mined:{b}"]["instances_shown_per_cluster_mean"] = _stat(np.mean, [c["instances_shown"] for c in mined])
        out[f"filter loss:{b}"] = filter_figures(mined, oracle, float("inf"))
        out[f"filter loss+symmetry:{b}"] = filter_figures(mined, oracle, None)
    return out


GOOD_F1 = 0.5
"""A good shape, for the filter's precision and recall (the threshold bench's)."""


def filter_figures(
    clusters: list[dict[str, Any]],
    oracle: dict[tuple[Any, Any], float],
    max_asymmetry: float | None,
    max_loss: float | None = None,
) -> dict[str, Any]:
    """The acceptance rule (:func:`~miner_core.pipeline.mining.rejection_reason` at the settings' defaults,
    the symmetry check at ``max_asymmetry`` and the loss limit at ``max_loss``: None the default, infinity off)
    over the mined ``clusters`` with a shape and a majority instance (the check holds those whose
    ``camera_source`` is ``copart``, as :func:`~miner_core.pipeline.mining.held_asymmetry`; rows without one,
    from before it was recorded, are taken as co-part): how many it accepts, its precision, recall and F0.5
    as a detector of good shapes (F1 >= :data:`GOOD_F1`), the mean F1 of the accepted shapes and its ratio to
    the mean oracle-hull F1 of their instances (``oracle``: ``(seed, instance)`` -> F1; None when an accepted
    shape's instance has none)."""
    from miner_core.evaluation.run_scoring import detector_scores
    from miner_core.pipeline.mining import held_asymmetry, rejection_reason
    from miner_core.settings import Settings

    d = {k: float(Settings.model_fields[k].default) for k in
         ("accept_max_loss", "accept_max_disagreeing", "accept_max_asymmetry")}  # fmt: skip
    limit = d["accept_max_asymmetry"] if max_asymmetry is None else max_asymmetry
    loss_limit = d["accept_max_loss"] if max_loss is None else max_loss
    scored = [c for c in clusters if c.get("f1") is not None and c.get("loss") is not None
              and c.get("instance") is not None]  # fmt: skip
    acc = np.array([rejection_reason(c["loss"], c.get("views_disagreeing"), loss_limit, d["accept_max_disagreeing"],
                                     held_asymmetry(c.get("mirror_asymmetry"), c.get("camera_source", "copart")),
                                     limit) is None
                    for c in scored], dtype=bool)  # fmt: skip
    f1 = np.array([c["f1"] for c in scored], dtype=float)
    p, r, f = detector_scores(acc, f1 >= GOOD_F1, 0.5)
    hull = [oracle.get((c["seed"], c["instance"])) for c, a in zip(scored, acc, strict=True) if a]
    known = [h for h in hull if h is not None]
    ratio = float(np.mean(f1[acc]) / np.mean(known)) if known and len(known) == len(hull) else None
    return {"max_asymmetry": limit, "max_loss": loss_limit, "shapes": len(scored), "accepted": int(acc.sum()),
            "precision": p, "recall": r, "f05": f, "mean_f1_accepted": _stat(np.mean, list(f1[acc])),
            "accepted_ratio_to_oracle": ratio}  # fmt: skip


def _world_rows(scene: Scene, seed: int, resolved: dict[str, Any], tmp: Path) -> tuple[list[Rung], list[Rung]]:
    """Every rung of every instance of one world (meshes under ``mesh``) and its mined clusters."""
    mined, clusters = {}, []
    for b in LADDER_BACKBONES:
        t0 = time.perf_counter()
        mined[b], cl = _mined_rungs(scene, b, tmp / f"mine-{seed}-{scene.size}")
        log.info("ladder world %d at %d px: mined with %s in %.0f s", seed, scene.size, b, time.perf_counter() - t0)
        clusters += [{"seed": seed, "px": scene.size, "backbone": b, **c} for c in cl]
    rows = []
    for inst in scene.truth.instances:
        t0 = time.perf_counter()
        rungs = _instance_rungs(scene, inst, {b: r.backbone for b, r in resolved.items()}, tmp)
        log.info("ladder world %d at %d px: shape %d of %d (%s) in %.0f s", seed, scene.size, inst.id + 1,
                 len(scene.truth.instances), inst.family, time.perf_counter() - t0)  # fmt: skip
        for b in LADDER_BACKBONES:
            rungs[f"mined:{b}"] = mined[b].get(inst.id) or {"f1": None, "cd": None, "error": "no cluster"}
        rows.append({"seed": seed, "px": scene.size, "instance": inst.id, "family": inst.family, **rungs})
    return rows, clusters


def bench_ladder(seeds: tuple[int, ...] = LADDER_SEEDS, sizes: tuple[int, ...] = LADDER_SIZES) -> dict[str, Any]:
    """The ladder on the worlds of ``seeds`` at each of ``sizes`` px (module docstring); the turntables show
    the first world at the last size."""
    from miner_core.features.backbones import resolve_backbone
    from miner_core.settings import get_settings

    st = get_settings()
    device = st.resolved_device()
    resolved = {b: resolve_backbone(b, None, st.weights_dir, device, strict=False) for b in LADDER_BACKBONES}
    fallbacks = {b: r.fallback.reason for b, r in resolved.items() if r.fallback is not None}
    out_dir = Path("benchmarks")
    rows: list[Rung] = []
    clusters: list[Rung] = []
    with tempfile.TemporaryDirectory() as tmp:
        for size in sizes:
            for seed in seeds:
                scene = ladder_world(Path(tmp) / f"world-{seed}-{size}", seed, size)
                new, cl = _world_rows(scene, seed, resolved, Path(tmp))
                if (seed, size) == (seeds[0], sizes[-1]):
                    meshes = {(r["instance"], k): r[k].get("mesh") for r in new for k in RUNGS}
                    turntables = _turntables(scene, new, meshes, out_dir / "ladder-turntables.png")
                for r in new:
                    for k in RUNGS:
                        r[k].pop("mesh", None)
                rows, clusters = rows + new, clusters + cl
    summary: dict[str, Any] = {}
    for size in sizes:
        at = _summary([r for r in rows if r["px"] == size], [c for c in clusters if c["px"] == size])
        summary |= {f"{k} @{size}px": v for k, v in at.items()}
    summary |= {"seeds": list(seeds), "sizes": list(sizes), "fallbacks": fallbacks,
                "peak_rss_mib": round(peak_rss_mib(), 1)}  # fmt: skip
    table = [{"seed": r["seed"], "px": r["px"], "instance": r["instance"], "family": r["family"],
              **{f"f1 {k}": r[k]["f1"] for k in RUNGS}} for r in rows]  # fmt: skip
    return {
        "summary": summary,
        "figures": {"f1_per_rung": str(_plot(rows, out_dir / "ladder.png")), "turntables": str(turntables)},
        "instances": table,
        "rungs_per_shape": rows,
        "clusters": clusters,
    }
