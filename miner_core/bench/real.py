"""The ``real`` benchmark suite: real photographs with calibrated cameras (registered into
:data:`miner_core.bench.runner.SUITES`).

The set is ``middlebury-dino`` (24 photographs of one object, calibrated cameras, conservative masks;
``<shared>/data/middlebury-dino/README.md``), found under ``$SHAPEMINER_REAL_DATA`` or ``../shared/data``
beside the repository. There is no ground-truth mesh: the reference is the visual hull carved from the given
cameras and masks (:func:`reference_hull`).

(a) each mask model's IoU against the provided masks and seconds per image, on the photographs and on a
    synthetic world (seed ``MASK_WORLD_SEED``; the default mask method was chosen on the photographs and on
    world seed 11, so this world is a held-out check);
(b) ``reconstruct`` with the given cameras (frozen): F1 against the hull;
(c) ``reconstruct`` with no cameras: co-part keypoints from the backbone, the camera pipeline (rigid
    factorization, upright cameras, pose search, bundle adjustment): median rotation error against the
    given cameras (after the robust global rotation of :func:`_rotation_error`, no reflection) and F1
    against the hull after alignment;
    and the same with point tracks instead of co-part keypoints (``keypoint_source="points"``: SIFT tracks,
    incremental structure from motion, cameras without the upright prior, since these photographs are rolled
    90 degrees against it), over the views the tracks place: with the cameras kept as the tracks place them
    (``point_tracks``), and refined by the silhouettes (``point_tracks_refined``);
(d) the photographs mined as a folder, as a user hands one over (:func:`mined_folder`): masks computed by the
    default mask method, the default backbone's clustering with the clusters that point tracks register
    together merged (``SHAPEMINER_MERGE_REGISTERED``), each cluster reconstructed without cameras as the
    settings say (``SHAPEMINER_TRACKS=auto``); per cluster its images, the track source used, the rotation
    error and the F1 against the hull; the clusters merged.
"""

from __future__ import annotations

import os
import tempfile
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

import cv2
import numpy as np
import trimesh
from numpy.typing import NDArray

from miner_core.bench.common import peak_rss_mib
from miner_core.errors import InputError
from miner_core.geometry.cameras import Camera
from miner_core.io.meshes import load_mesh
from miner_core.metrics.cameras import silhouette_iou
from miner_core.recon.report import ClusterReport

if TYPE_CHECKING:
    from miner_core.features.backbones import ResolvedBackbone
    from miner_core.recon.cluster_reconstruction import ClusterOutputs

MASK_WORLD_SEED = 402
MASK_MODELS = ("u2net", "u2netp", "isnet-medium", "isnet-small", "grabcut")


def real_data_dir() -> Path:
    """``$SHAPEMINER_REAL_DATA``, else ``<repository>/../shared/data``."""
    env = os.environ.get("SHAPEMINER_REAL_DATA")
    return Path(env) if env else Path(__file__).resolve().parents[3] / "shared" / "data"


def dino_set() -> Path:
    """The middlebury-dino folder (``images/``, ``masks/``, ``cameras.json``); InputError when absent."""
    d = real_data_dir() / "middlebury-dino"
    if not (d / "cameras.json").is_file():
        raise InputError(d, "real-photo set not found (set SHAPEMINER_REAL_DATA to the folder holding it)")
    return d


def load_cameras(path: Path, folder: Path) -> tuple[list[str], list[Camera]]:
    """File stems and cameras (OpenCV, world-to-camera, each image's pixel frame) of a cameras file."""
    import json

    from PIL import Image

    data = json.loads(path.read_text())
    stems, cams = [], []
    for e in data["images"]:
        with Image.open(folder / e["file"]) as im:
            w, h = im.size
        stems.append(Path(e["file"]).stem)
        cams.append(Camera(R=np.asarray(e["R"]), t=np.asarray(e["t"]), K=np.asarray(e["K"]), width=w, height=h))
    return stems, cams


def reference_hull(masks: list[NDArray[np.bool_]], cameras: list[Camera], resolution: int = 128) -> trimesh.Trimesh:
    """The visual hull of ``masks`` from ``cameras``, in the cameras' world frame: carved on a cube around
    the silhouettes' centre (:func:`~miner_core.geometry.frame.silhouette_centre`) of 1.5 x the object's
    back-projected radius."""
    from miner_core.evaluation.oracle import visual_hull
    from miner_core.geometry.frame import shift_cameras, silhouette_centre
    from miner_core.recon.optimize import object_radius

    c = silhouette_centre(masks, cameras)
    shifted = shift_cameras(cameras, c)
    grid = visual_hull(masks, shifted, resolution=resolution, extent=1.5 * object_radius(masks, shifted))
    mesh = grid.to_mesh()
    mesh.apply_translation(c)
    return mesh


def mask_ious(
    images: list[Path], truth: list[Path], methods: tuple[str, ...], weights_dir: Path
) -> list[dict[str, Any]]:
    """IoU against ``truth`` (masks, object = nonzero) and seconds per image of each mask method; a method
    whose model is not installed is listed with the reason."""
    from miner_core.errors import WeightsMissingError
    from miner_core.features.masks import make_masker
    from miner_core.io.images import read_mask, read_rgb

    rows: list[dict[str, Any]] = []
    for name in methods:
        try:
            masker = make_masker(name, weights_dir=weights_dir)
        except WeightsMissingError as e:
            rows.append({"method": name, "skipped": str(e)})
            continue
        ious = []
        t0 = time.perf_counter()
        for img, gt_path in zip(images, truth, strict=True):
            gt = read_mask(gt_path)
            pred = np.asarray(masker(read_rgb(img), img.name), bool)
            ious.append(silhouette_iou(pred, gt))
        rows.append(
            {
                "method": name,
                "iou_mean": float(np.mean(ious)),
                "iou_median": float(np.median(ious)),
                "iou_min": float(np.min(ious)),
                "seconds_per_image": (time.perf_counter() - t0) / len(images),
            }
        )
    return rows


def _f1(mesh: trimesh.Trimesh, ref: trimesh.Trimesh, align: bool) -> dict[str, float]:
    from miner_core.metrics.shape import evaluate_shape

    m = evaluate_shape(mesh, ref, align=align)
    return {"f1": float(m.f1), "cd": float(m.cd)}


def _cameras_by_stem(cams_json: Path) -> dict[str, dict[str, Any]]:
    """A reconstruction's ``cameras.json`` entries (``file``, ``R``, ``t``, ``K``) by file stem; none when the
    file is missing."""
    import json

    if not cams_json.is_file():
        return {}
    return {Path(e["file"]).stem: e for e in json.loads(cams_json.read_text())["images"]}


def _rotation_error(cams_json: Path, stems: list[str], truth: dict[str, Camera]) -> dict[str, Any]:
    """Each view's rotation error (degrees) against ``truth`` after the robust (least-median) alignment, so that
    one misplaced view shows as itself instead of turning the others (:mod:`miner_core.metrics.cameras`),
    and the median of the least-squares alignment beside it."""
    from miner_core.metrics.cameras import rotation_errors

    est = {s: np.asarray(e["R"]) for s, e in _cameras_by_stem(cams_json).items()}
    common = [s for s in stems if s in est]
    R_est, R_gt = np.stack([est[s] for s in common]), np.stack([truth[s].R for s in common])
    err = rotation_errors(R_est, R_gt, allow_reflection=False, robust=True)
    return {
        "median_deg": float(err.median_deg),
        "median_deg_least_squares": float(rotation_errors(R_est, R_gt, allow_reflection=False).median_deg),
        "per_view_deg": [round(float(x), 2) for x in err.errors_deg],
        "views": len(common),
    }


def triangulate(uv: NDArray[np.float64], cameras: list[Camera]) -> NDArray[np.float64]:
    """(3,) world point seen at pixels ``uv`` (V, 2) by ``cameras`` (V of them): linear DLT, the smallest
    right singular vector of the stacked ``u P_3 - P_1``, ``v P_3 - P_2`` rows."""
    A = []
    for (u, v), c in zip(uv, cameras, strict=True):
        P = c.K @ np.hstack([c.R, c.t[:, None]])
        A += [u * P[2] - P[0], v * P[2] - P[1]]
    X = np.linalg.svd(np.asarray(A))[2][-1]
    return np.asarray(X[:3] / X[3])


def track_residuals(points: NDArray[np.float64], cameras: list[Camera]) -> list[dict[str, Any]]:
    """How consistent keypoint tracks are with a rigid object: each track ``points[:, k]`` (F, K, 2; NaN =
    unseen) seen in 3 or more views is triangulated from the true ``cameras`` (linear DLT), and its
    reprojection residuals (pixels) are summarised. A rigid 3D point gives about a pixel."""
    rows = []
    for k in range(points.shape[1]):
        seen = np.nonzero(np.isfinite(points[:, k]).all(1))[0]
        if len(seen) < 3:
            continue
        X = triangulate(points[seen, k], [cameras[f] for f in seen])
        r = [float(np.linalg.norm(cameras[f].project(X[None]).uv[0] - points[f, k])) for f in seen]
        rows.append({"track": k, "views": len(seen), "median_px": round(float(np.median(r)), 2),
                     "max_px": round(float(np.max(r)), 2)})  # fmt: skip
    return rows


def _synthetic_mask_ious(root: Path, weights_dir: Path) -> list[dict[str, Any]]:
    """:func:`mask_ious` of :data:`MASK_MODELS` on a synthetic world generated into ``root / "w"`` (seed
    :data:`MASK_WORLD_SEED`: 6 shapes, 8 views of 128 px, mixed textures), against its true masks."""
    from miner_core.synthetic.world import SynthConfig, generate_world

    world = root / "w"
    generate_world(SynthConfig(shapes=6, views=8, size=128, seed=MASK_WORLD_SEED, texture_mode="mixed"), world)
    syn = sorted((world / "images").glob("*.jpg"))
    return mask_ious(syn, [world / "masks" / f"{p.stem}.png" for p in syn], MASK_MODELS, weights_dir)


def _given_cameras_figures(rb_: ClusterOutputs, hull: trimesh.Trimesh, t0: float) -> dict[str, Any]:
    """(b) of the module docstring from its reconstruction ``rb_``: F1 and Chamfer distance of its mesh
    against ``hull`` (no alignment), its reprojection loss, and the seconds since ``t0`` (the run's start)."""
    return {
        **_f1(load_mesh(rb_.mesh_ply), hull, align=False),
        "reprojection_loss": rb_.report.cluster.reprojection_loss,
        "seconds": round(time.perf_counter() - t0, 1),
    }


def _no_cameras_figures(
    rb: ResolvedBackbone,
    rc: ClusterOutputs,
    hull: trimesh.Trimesh,
    images: list[Path],
    masks: list[NDArray[np.bool_]],
    cams: list[Camera],
    truth: dict[str, Camera],
    t0: float,
) -> dict[str, Any]:
    """(c) of the module docstring from its reconstruction ``rc`` with backbone ``rb``: F1 and Chamfer
    distance against ``hull`` after alignment, the rotation error against the ``truth`` cameras (by file
    stem) of the views used, the co-part keypoint tracks of ``images`` (with their ``masks``) and their
    residuals in pixels under the true ``cams`` (:func:`track_residuals`), the views left out, the
    reprojection loss, and the seconds since ``t0`` (the run's start, keypoints included)."""
    from miner_core.features.copart import keypoints_from_backbone
    from miner_core.io.images import read_rgb

    kp = keypoints_from_backbone([read_rgb(p) for p in images], rb.backbone, masks)
    tracks = track_residuals(kp.points, cams)
    return {
        "backbone": rb.backbone.name,
        "fallback": None if rb.fallback is None else rb.fallback.reason,
        "keypoint_tracks_under_true_cameras": tracks,
        "keypoint_track_median_residual_px": float(np.median([t["median_px"] for t in tracks])) if tracks else None,
        **_mined_figures(rc, hull, truth, t0),
    }


def _mined_figures(rc: ClusterOutputs, hull: trimesh.Trimesh, truth: dict[str, Camera], t0: float) -> dict[str, Any]:
    """Of a reconstruction ``rc`` without cameras: F1 and Chamfer distance against ``hull`` after alignment,
    the rotation error against the ``truth`` cameras (by file stem) of the views used, the views left out
    with their reasons, the reprojection loss and the seconds since ``t0``."""
    used = [Path(e.file).stem for e in rc.report.images]
    return {
        **_f1(load_mesh(rc.mesh_ply), hull, align=True),
        "rotation_error": _rotation_error(rc.cameras_json, used, truth),
        "views_used": len(used),
        "left_out": [e.model_dump() for e in rc.report.init.left_out],
        "reprojection_loss": rc.report.cluster.reprojection_loss,
        "seconds": round(time.perf_counter() - t0, 1),
    }


def mined_folder(d: Path, hull: trimesh.Trimesh, truth: dict[str, Camera], tmp: Path) -> dict[str, Any]:
    """(d) of the module docstring: ``d``'s photographs mined as a folder (no masks, no cameras) into a
    catalogue and store under ``tmp``, with the default models; per cluster its images, the views used, the
    track source, the rotation error against ``truth`` and the F1 against ``hull``; the computed masks' IoU
    against the set's own, and the seconds."""
    from sqlalchemy import select

    from miner_core.catalogue.db import open_catalogue
    from miner_core.catalogue.models import Run
    from miner_core.io.images import read_mask
    from miner_core.pipeline.mining import mine_sequential
    from miner_core.pipeline.run_names import run_dir
    from miner_core.settings import Settings, get_settings

    here = get_settings()
    st = Settings(data_dir=tmp / "mined", database_url=f"sqlite:///{tmp}/mined.db", store_url=f"file://{tmp}/store",
                  weights_dir=here.weights_dir, seed=0)  # fmt: skip
    t0 = time.perf_counter()
    summary = mine_sequential(d / "images", None, "real-dino", st, min_size=5)
    run = run_dir(st.data_dir, "real-dino")
    clusters = []
    for c in sorted((run / "clusters").iterdir()):
        out = c / "out"
        if not (out / "report.json").is_file():
            clusters.append({"cluster": c.name, "images": len(list((c / "images").iterdir())), "failed": True})
            continue
        rc = ClusterReport.model_validate_json((out / "report.json").read_text())
        used = [e.file for e in rc.images]
        rot = _rotation_error(out / "cameras.json", used, truth)
        clusters.append({"cluster": c.name, "images": len(used) + len(rc.init.left_out), "views_used": len(used),
                         "tracks": rc.init.source, "focal_factor": (rc.init.focal or {}).get("factor"),
                         **_f1(load_mesh(out / "mesh.ply"), hull, align=True),
                         "rotation_median_deg": rot["median_deg"], "rotation_per_view_deg": rot["per_view_deg"],
                         "rotation_median_deg_least_squares": rot["median_deg_least_squares"],
                         "reprojection_loss": rc.cluster.reprojection_loss,
                         "mirror_asymmetry": rc.cluster.mirror_asymmetry})  # fmt: skip
    picture = mined_picture(run, d / "images", list(truth), Path("benchmarks") / "real-mined.png")
    ious = [silhouette_iou(read_mask(run / "masks" / f"{s}.png"), read_mask(d / "masks" / f"{s}.png"))
            for s in truth if (run / "masks" / f"{s}.png").is_file()]  # fmt: skip
    with open_catalogue(st.database_url)() as s:
        group = s.scalars(select(Run).where(Run.name == "real-dino")).one().stages.get("group", {})
    return {"mask_method": st.mask_method, "mask_iou_mean": float(np.mean(ious)) if ious else None,
            "images": len(truth), "clusters": clusters, "accepted": summary.get("accepted"),
            "clusters_merged": group.get("clusters_merged"), "picture": str(picture),
            "images_clustered": sum(c["images"] for c in clusters),
            "seconds": round(time.perf_counter() - t0, 1)}  # fmt: skip


def mined_picture(run: Path, images: Path, stems: list[str], path: Path, height: int = 96) -> Path:
    """``path``: one row per mined cluster of ``run`` (its photos from ``images``; those its cameras placed
    with the mined mesh's silhouette under them, the rest labelled "left out"), then the photos of
    ``stems`` in no cluster; tiles ``height`` pixels high, 12 to a row."""
    from miner_core.io.images import read_rgb
    from miner_core.render.figures import label, save_grid
    from miner_core.render.overlay import overlay

    def tile(stem: str, text: str, cam: dict[str, Any] | None, mesh: trimesh.Trimesh | None) -> NDArray[np.uint8]:
        rgb = read_rgb(images / f"{stem}.png")
        if cam is not None and mesh is not None:
            rgb = overlay(rgb, mesh, cam["R"], cam["t"], cam["K"])
        small = cv2.resize(rgb, (round(rgb.shape[1] * height / rgb.shape[0]), height), interpolation=cv2.INTER_AREA)
        return label(np.asarray(small, dtype=np.uint8), text)

    rows: list[list[NDArray[np.uint8]]] = []
    seen: set[str] = set()
    for c in sorted((run / "clusters").iterdir()):
        out, files = c / "out", sorted(Path(f).stem for f in (c / "images").iterdir())
        cams = _cameras_by_stem(out / "cameras.json")
        mesh = load_mesh(out / "mesh.ply") if (out / "mesh.ply").is_file() else None
        tiles = [tile(f, f"{c.name} {'placed' if f in cams else 'left out'}", cams.get(f), mesh) for f in files]
        rows += [tiles[k : k + 12] for k in range(0, len(tiles), 12)]
        seen.update(files)
    rest = [tile(f, "no cluster", None, None) for f in stems if f not in seen]
    rows += [rest[k : k + 12] for k in range(0, len(rest), 12)]
    return save_grid(rows or [[np.zeros((height, height, 3), np.uint8)]], path)


def _real_summary(out: dict[str, Any], hull_self: float) -> dict[str, Any]:
    """The suite's headline figures from its details ``out``: mean mask IoU by method (photographs and
    synthetic world) and seconds per image on the photographs, F1 against the hull with and without the
    given cameras, the no-camera F1 over ``hull_self`` (the hull's F1 against itself after alignment), the
    median rotation error (degrees), the co-part tracks' median residual (pixels), the backbone and the peak
    resident MiB."""
    return {
        "mask_iou_real": {r["method"]: round(r["iou_mean"], 4) for r in out["masks_real"] if "iou_mean" in r},
        "mask_iou_synthetic": {r["method"]: round(r["iou_mean"], 4) for r in out["masks_synthetic"] if "iou_mean" in r},
        "mask_seconds_per_image": {
            r["method"]: round(r["seconds_per_image"], 3) for r in out["masks_real"] if "iou_mean" in r
        },
        "f1_given_cameras_vs_hull": out["given_cameras"]["f1"],
        "f1_no_cameras_vs_hull": out["no_cameras"]["f1"],
        "ratio_no_cameras_to_hull": out["no_cameras"]["f1"] / max(hull_self, 1e-9),
        "f1_hull_vs_itself_aligned": hull_self,
        "rotation_error_no_cameras_median_deg": out["no_cameras"]["rotation_error"]["median_deg"],
        "copart_track_median_residual_px": out["no_cameras"]["keypoint_track_median_residual_px"],
        "backbone": out["no_cameras"]["backbone"],
        "f1_point_tracks_vs_hull": out["point_tracks"]["f1"],
        "ratio_point_tracks_to_hull": out["point_tracks"]["f1"] / max(hull_self, 1e-9),
        "rotation_error_point_tracks_median_deg": out["point_tracks"]["rotation_error"]["median_deg"],
        "point_tracks_views_used": out["point_tracks"]["views_used"],
        "f1_point_tracks_refined_vs_hull": out["point_tracks_refined"]["f1"],
        "rotation_error_point_tracks_refined_median_deg": out["point_tracks_refined"]["rotation_error"]["median_deg"],
        "mined_folder_clusters": len(out["mined_folder"]["clusters"]),
        "mined_folder_clusters_merged": out["mined_folder"]["clusters_merged"],
        "mined_folder_images_clustered": out["mined_folder"]["images_clustered"],
        "mined_folder_f1_vs_hull": [c.get("f1") for c in out["mined_folder"]["clusters"]],
        "mined_folder_tracks": [c.get("tracks") for c in out["mined_folder"]["clusters"]],
        "peak_rss_mib": round(peak_rss_mib(), 1),
    }


def bench_real(backbone: str = "dinov2_vits14_focus", iters: int = 800) -> dict[str, Any]:
    """The real-photo suite (module docstring)."""
    from miner_core.features.backbones import resolve_backbone
    from miner_core.io.images import read_mask
    from miner_core.recon.cluster_reconstruction import reconstruct_cluster
    from miner_core.recon.optimize import ReconConfig
    from miner_core.settings import get_settings

    st = get_settings()
    d = dino_set()
    stems, cams = load_cameras(d / "cameras.json", d / "images")
    images = [d / "images" / f"{s}.png" for s in stems]
    gt_masks = [d / "masks" / f"{s}.png" for s in stems]
    masks = [read_mask(p) for p in gt_masks]
    truth = dict(zip(stems, cams, strict=True))
    hull = reference_hull(masks, cams)
    out: dict[str, Any] = {"set": str(d), "views": len(stems), "image_size": [cams[0].width, cams[0].height]}

    # (a) masks
    out["masks_real"] = mask_ious(images, gt_masks, MASK_MODELS, st.weights_dir)
    with tempfile.TemporaryDirectory() as tmp:
        out["masks_synthetic"] = _synthetic_mask_ious(Path(tmp), st.weights_dir)

        # (b) the given cameras, frozen
        t0 = time.perf_counter()
        frozen = ReconConfig(iters=iters, optimize_rotation=False, optimize_translation=False, optimize_focal=False)
        rb_ = reconstruct_cluster(d / "images", Path(tmp) / "b", frozen, masks_dir=d / "masks",
                                  cameras_file=d / "cameras.json", max_side=st.recon_max_side)  # fmt: skip
        out["given_cameras"] = _given_cameras_figures(rb_, hull, t0)

        # (c) no cameras: co-part keypoints from the backbone, then the camera pipeline
        rb = resolve_backbone(backbone, None, st.weights_dir, st.resolved_device(), strict=False)
        t0 = time.perf_counter()
        rc = reconstruct_cluster(d / "images", Path(tmp) / "c", ReconConfig(iters=iters), masks_dir=d / "masks",
                                 backbone=rb.backbone, camera_prior=st.camera_prior, pose_search=st.pose_search,
                                 max_side=st.recon_max_side)  # fmt: skip
        out["no_cameras"] = _no_cameras_figures(rb, rc, hull, images, masks, cams, truth, t0)

        # (c) with point tracks instead of co-part keypoints (photographs of one object): SIFT tracks and
        # incremental structure from motion; the photos are rolled 90 deg against the upright prior, so none.
        # Once with the cameras refined by the silhouettes, once with them kept as the tracks place them
        for key, refine in (("point_tracks_refined", True), ("point_tracks", False)):
            t0 = time.perf_counter()
            pcfg = ReconConfig(iters=iters, optimize_rotation=refine, optimize_translation=refine,
                               optimize_focal=refine)  # fmt: skip
            rp = reconstruct_cluster(d / "images", Path(tmp) / key, pcfg, masks_dir=d / "masks",
                                     camera_prior="none", pose_search=False, max_side=st.recon_max_side,
                                     keypoint_source="points")  # fmt: skip
            out[key] = _mined_figures(rp, hull, truth, t0)

        # (d) the photographs mined as a folder: computed masks, clustering, no cameras
        out["mined_folder"] = mined_folder(d, hull, truth, Path(tmp))
        hull_self = _f1(hull, hull, align=True)["f1"]  # the metric's own ceiling (alignment noise)
    return {
        "summary": _real_summary(out, hull_self),
        "details": out,
        "targets": {"rotation_error_no_cameras_median_deg": "<= 15", "ratio_no_cameras_to_hull": ">= 0.8",
                    "rotation_error_point_tracks_median_deg": "<= 15", "ratio_point_tracks_to_hull": ">= 0.8"},
    }
