"""One cluster end to end, as ``shapeminer reconstruct`` runs it: images and masks from folders, initial
cameras from a cameras file or from keypoints (rigid factorization + Eq. 4), bundle-adjusting occupancy
reconstruction, meshing, reprojection error, and the outputs ``mesh.ply``, ``mesh.glb``, ``cameras.json``
and ``report.json``.

File formats (cameras in the OpenCV convention, world-to-camera, each image's pixel frame):

* cameras: ``{"images": [{"file", "R": 3x3, "t": 3, "K": 3x3}]}``
* keypoints: ``{"images": [{"file", "points": [[u, v] or null, ...]}]}`` (the same point order in every image)

The images of the cluster are those the file lists; masks match images by file stem. With neither file,
every image of the folder is in the cluster and the keypoints come from the co-part stage
(:mod:`miner_core.features.copart`) on the configured backbone (the weights-free stand-in when its
weights are missing, recorded in the report); images with fewer than 3 keypoints are left out (listed in
the report with the reason) and points seen in fewer than 2 images are dropped.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from miner_core.cameras import Camera
from miner_core.errors import InputError
from miner_core.geometry.factorization import measurement_matrix, rigid_factorization
from miner_core.geometry.frame import (
    pixel_scale_matrix,
    rescale_camera,
    shift_cameras,
    silhouette_centre,
    working_size,
)
from miner_core.geometry.init import initialise_cameras
from miner_core.geometry.priors import check_camera_prior
from miner_core.geometry.upright import cheapest_twin, upright_twins
from miner_core.image_io import IMAGE_EXTENSIONS, image_size, read_mask
from miner_core.mesh_io import save_mesh
from miner_core.recon.mesh import extract_mesh
from miner_core.recon.optimize import ReconConfig, reconstruct
from miner_core.recon.pose_search import pose_search_report, search_poses
from miner_core.recon.score import reprojection_error


@dataclass
class ClusterOutputs:
    """Paths written by :func:`reconstruct_cluster` and the report it wrote."""

    mesh_ply: Path
    mesh_glb: Path
    cameras_json: Path
    report_json: Path
    report: dict[str, Any]


def _read_json(path: Path) -> dict[str, Any]:
    if not path.is_file():
        raise InputError(path, "missing")
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise InputError(path, f"not valid JSON ({e.msg} at line {e.lineno})") from None
    if not isinstance(data, dict) or not isinstance(data.get("images"), list) or not data["images"]:
        raise InputError(path, 'expected {"images": [...]} with at least one image')
    return data


def _find(folder: Path, stem: str, exts: tuple[str, ...], what: str) -> Path:
    for ext in exts:
        p = folder / f"{stem}{ext}"
        if p.is_file():
            return p
    raise InputError(folder / stem, f"no {what} with this name in {folder}")


def _matrix(entry: dict[str, Any], key: str, shape: tuple[int, ...], src: Path) -> NDArray[np.float64]:
    try:
        arr = np.asarray(entry[key], dtype=np.float64)
    except (KeyError, TypeError, ValueError):
        raise InputError(src, f"{entry.get('file')}: missing or malformed {key!r}") from None
    if arr.shape != shape or not np.all(np.isfinite(arr)):
        raise InputError(src, f"{entry.get('file')}: {key!r} must be a finite {shape} array")
    return arr


def load_cluster(
    folder: Path, masks_dir: Path, listing: dict[str, Any], src: Path
) -> tuple[list[str], list[NDArray[np.bool_]], int, int]:
    """Names (file stems), masks (H, W) and the common image size of the images a file lists."""
    if not folder.is_dir():
        raise InputError(folder, "not a folder")
    if not masks_dir.is_dir():
        raise InputError(masks_dir, "not a folder (pass --masks)")
    stems, masks = [], []
    size: tuple[int, int] | None = None
    for entry in listing["images"]:
        if not isinstance(entry, dict) or "file" not in entry:
            raise InputError(src, 'every image entry needs a "file"')
        stem = Path(str(entry["file"])).stem
        img_path = _find(folder, stem, IMAGE_EXTENSIONS, "image")
        wh = image_size(img_path)
        if size is None:
            size = wh
        elif wh != size:
            raise InputError(img_path, f"is {wh[0]}x{wh[1]} but the cluster's images are {size[0]}x{size[1]}")
        m = read_mask(_find(masks_dir, stem, (".png",), "mask"))
        if m.shape != (wh[1], wh[0]):
            raise InputError(
                masks_dir / f"{stem}.png", f"mask is {m.shape[1]}x{m.shape[0]} but its image is {wh[0]}x{wh[1]}"
            )
        stems.append(stem)
        masks.append(m)
    assert size is not None
    return stems, masks, size[0], size[1]


def copart_keypoints_listing(
    folder: Path, stems: list[str], masks: list[NDArray[np.bool_]], backbone: Any
) -> tuple[dict[str, Any], dict[str, Any]]:
    """Keypoints of the cluster's images from the co-part stage, as a keypoints listing, and what to report."""
    from miner_core.features.copart import keypoints_from_backbone
    from miner_core.image_io import read_rgb

    imgs = [read_rgb(_find(folder, st, IMAGE_EXTENSIONS, "image")) for st in stems]
    kp = keypoints_from_backbone(imgs, backbone, masks)
    listing = {
        "images": [
            {"file": st, "points": [None if not np.isfinite(p).all() else [float(p[0]), float(p[1])] for p in row]}
            for st, row in zip(stems, kp.points, strict=True)
        ]
    }
    info = {"segments": kp.copart.n_segments, "kept_segments": kp.copart.kept.tolist(), "backbone": backbone.name}
    return listing, info


def reconstruct_cluster(
    folder: Path,
    out: Path,
    cfg: ReconConfig,
    masks_dir: Path | None = None,
    cameras_file: Path | None = None,
    keypoints_file: Path | None = None,
    z: float = 5.0,
    progress: Callable[[int, int, float], None] | None = None,
    backbone: Any = None,
    fallbacks: list[dict[str, Any]] | None = None,
    camera_prior: str = "upright",
    pose_search: bool = True,
    max_side: int | None = 160,
) -> ClusterOutputs:
    """Reconstruct one cluster and write its outputs to ``out`` (see the module docstring). ``backbone``
    (a :class:`~miner_core.features.backbones.Backbone`) is needed when neither file is given.
    ``camera_prior`` (:data:`~miner_core.geometry.priors.CAMERA_PRIORS`) shapes the cameras initialised from
    keypoints; with ``pose_search`` and the upright prior, the silhouettes also settle the depth reversal and
    choose the views' poses among their keypoint hypotheses, alternated with the bundle adjustment
    (:mod:`miner_core.recon.pose_search`). Resize policy: the reconstruction works on the masks resized so
    that the longer side is at most ``max_side`` pixels (None: as they are; cameras and keypoints are mapped
    with :func:`~miner_core.geometry.frame.pixel_scale_matrix`), and writes cameras in each image's own pixel
    frame."""
    if cameras_file is not None and keypoints_file is not None:
        raise InputError("--cameras/--keypoints", "give at most one of them")
    check_camera_prior(camera_prior, "--camera-prior")
    src = cameras_file or keypoints_file
    masks_dir = masks_dir or folder.parent / "masks"
    left_out: list[dict[str, str]] = []
    copart_info: dict[str, Any] = {}
    t0 = time.perf_counter()
    if src is None:
        if backbone is None:
            raise InputError("--backbone", "co-part keypoints need a backbone")
        from miner_core.image_io import list_images

        src = folder
        all_listing = {"images": [{"file": p.name} for p in list_images(folder)]}
        if not all_listing["images"]:
            raise InputError(folder, "no images in this folder")
        stems, masks, width, height = load_cluster(folder, masks_dir, all_listing, folder)
        listing, copart_info = copart_keypoints_listing(folder, stems, masks, backbone)
        arr = np.array([[[np.nan, np.nan] if p is None else p for p in e["points"]] for e in listing["images"]])
        seen = np.isfinite(arr).all(2)
        good_pts = seen.sum(0) >= 2
        keep = [i for i in range(len(stems)) if seen[i, good_pts].sum() >= 3]
        for i in sorted(set(range(len(stems))) - set(keep)):
            left_out.append({"file": stems[i], "reason": f"{int(seen[i, good_pts].sum())} co-part keypoints (need 3)"})
        if len(keep) < 3:
            raise InputError(folder, f"only {len(keep)} images have 3 or more co-part keypoints; need 3")
        listing = {
            "images": [
                {"file": stems[i], "points": [listing["images"][i]["points"][p] for p in np.nonzero(good_pts)[0]]}
                for i in keep
            ]
        }
        stems, masks = [stems[i] for i in keep], [masks[i] for i in keep]
        keypoints_listing: dict[str, Any] | None = listing
    else:
        listing = _read_json(src)
        stems, masks, width, height = load_cluster(folder, masks_dir, listing, src)
        keypoints_listing = listing if keypoints_file is not None else None
    init_info: dict[str, Any] = {}
    search_here = False
    centre: NDArray[np.float64] | None = None
    full_w, full_h = width, height
    width, height = working_size(full_w, full_h, max_side)
    to_work = pixel_scale_matrix(width / full_w, height / full_h)
    if (width, height) != (full_w, full_h):
        masks = [
            np.asarray(cv2.resize(m.astype(np.float32), (width, height), interpolation=cv2.INTER_AREA) >= 0.5)
            for m in masks
        ]
    if cameras_file is not None:
        cams = [
            Camera(
                R=_matrix(e, "R", (3, 3), src),
                t=_matrix(e, "t", (3,), src),
                K=to_work @ _matrix(e, "K", (3, 3), src),
                width=width,
                height=height,
            )
            for e in listing["images"]
        ]
        init_info["source"] = "cameras"
        # the field is a cube around the world origin: put the origin where the cameras look at the object
        # (a calibration rig's origin may lie at the object's foot or beside it); written back undone
        centre = silhouette_centre(masks, cams)
        cams = shift_cameras(cams, centre)
        init_info["recentred_origin"] = centre.tolist()
    else:
        assert keypoints_listing is not None
        rows = []
        for e in keypoints_listing["images"]:
            pts = e.get("points")
            if not isinstance(pts, list):
                raise InputError(src, f"{e['file']}: missing 'points'")
            row = [[np.nan, np.nan] if p is None else p for p in pts]
            try:
                arr_row = np.asarray(row, dtype=np.float64)
            except (TypeError, ValueError):
                raise InputError(src, f"{e['file']}: points must be [u, v] pairs or null") from None
            given = np.array([p is not None for p in pts], dtype=bool)
            if arr_row.ndim != 2 or arr_row.shape[1:] != (2,):
                raise InputError(src, f"{e['file']}: points must be [u, v] pairs or null")
            if not np.all(np.isfinite(arr_row[given])):
                raise InputError(src, f"{e['file']}: NaN or infinite keypoint (use null for a missing point)")
            rows.append(row)
        if len({len(r) for r in rows}) != 1:
            raise InputError(src, "every image must list the same number of points")
        arr = np.asarray(rows, dtype=np.float64)
        if arr.ndim != 3 or arr.shape[2] != 2:
            raise InputError(src, "points must be [u, v] pairs or null")
        arr = arr * to_work[[0, 1], [0, 1]] + to_work[:2, 2]  # into the working pixel frame
        W, vis = measurement_matrix(arr)
        fact = rigid_factorization(W, vis, names=stems, seed=cfg.seed)
        search_here = pose_search and camera_prior == "upright"
        if search_here:
            twins = upright_twins(fact, W, width, height, z=z)
            init = cheapest_twin(twins)  # what initialise_cameras(prior="upright") gives
        else:
            init = initialise_cameras(fact, W, width, height, z=z, prior=camera_prior)
        cams = init.cameras
        init_info = {
            "source": "keypoints" if keypoints_file is not None else "copart",
            **copart_info,
            "left_out": left_out,
            "fallbacks": fallbacks or [],
            "rejected_entries": int(fact.rejected.sum()),
            "factorization_residual_px": fact.residuals.tolist(),
            "camera_prior": camera_prior,
            "reflected": init.reflected,
            "perspective_residual_px": init.residuals.tolist(),
        }
        if pose_search and not search_here:
            init_info["pose_search"] = {"skipped": f"needs the upright camera prior (got {camera_prior!r})"}
    t_init = time.perf_counter() - t0
    image_loss = None
    if search_here:
        found = search_poses(masks, [tw for _, tw in twins], W, fact.inliers, cfg, names=stems, progress=progress)
        res, image_loss = found.best.result, found.best.image_losses
        init_info["pose_search"] = {
            **pose_search_report(found, stems),
            "twin_by_keypoint_cost": "reversed" if init.reflected else "direct",
        }
        init_info["reflected"] = found.init.reflected  # the twin the reconstruction started from
        init_info["perspective_residual_px"] = found.init.residuals.tolist()
    else:
        res = reconstruct(masks, cams, cfg, names=stems, progress=progress)
    t1 = time.perf_counter()
    fm = extract_mesh(res.field, masks, res.cameras)
    err = reprojection_error(res.field, masks, res.cameras, fm.ious, loss=image_loss)
    t_mesh = time.perf_counter() - t1
    mesh, out_cams = fm.mesh, res.cameras
    if centre is not None:  # back into the frame of the given cameras
        mesh = mesh.copy()
        mesh.apply_translation(centre)
        out_cams = shift_cameras(res.cameras, -centre)
    out_cams = [rescale_camera(c, full_w, full_h) for c in out_cams]  # each image's own pixel frame
    out.mkdir(parents=True, exist_ok=True)
    ply = save_mesh(mesh, out / "mesh.ply")
    glb = save_mesh(mesh, out / "mesh.glb")
    cams_json = out / "cameras.json"
    cams_json.write_text(
        json.dumps({"images": [{"file": s, **c.to_json()} for s, c in zip(stems, out_cams, strict=True)]}, indent=1)
    )
    report = {
        "images": [
            {"file": s, "reprojection_loss": float(lo), "one_minus_iou": float(oi)}
            for s, lo, oi in zip(stems, err.loss, err.one_minus_iou, strict=True)
        ],
        "cluster": {
            "reprojection_loss": err.cluster_loss,
            "one_minus_iou": err.cluster_one_minus_iou,
            "mesh_level": fm.level,
            "faces": len(fm.mesh.faces),
        },
        "init": init_info,
        "timings_s": {"init": t_init, "optimise": res.seconds, "mesh_and_score": t_mesh},
        "working_size": [width, height],
        "image_size": [full_w, full_h],
        "device": res.device,
        "settings": asdict(cfg),
    }
    rep = out / "report.json"
    rep.write_text(json.dumps(report, indent=1))
    return ClusterOutputs(ply, glb, cams_json, rep, report)
