"""The stages of one mining run over a folder of images, as plain functions (the flows wrap them).

1. :func:`prepare_masks` -- masks for every image: the provided folder, else each image's own cut-out or one
   computed with the configured mask method, written to ``run_dir/masks/<stem>.png`` (refused masks recorded).
2. grouping -- embeddings and clustering (:func:`miner_core.features.grouping.group_folder`).
3. per cluster -- :func:`cluster_folder` links its images and masks under ``run_dir/clusters/<id>/`` and
   :func:`miner_core.recon.cluster_reconstruction.reconstruct_cluster` runs co-part keypoints, factorization, bundle
   adjustment, meshing and reprojection error there.
4. :func:`file_run` -- images, clusters, shapes and poses into the catalogue and the store, one cluster
   per transaction (:mod:`miner_core.catalogue.filing`); a shape is accepted when its converged
   reprojection loss is at most ``accept_max_loss``, its mesh's asymmetry about its best mirror plane at most
   ``accept_max_asymmetry`` when its cameras came from co-part keypoints (:mod:`miner_core.recon.symmetry`) and
   at most ``accept_max_disagreeing`` of its views disagree with the hull of the others
   (:mod:`miner_core.recon.agreement`); otherwise the catalogue records why (:func:`rejection_reason`).
5. :func:`export_manifest` -- the run as the JSON manifest of docs/design.md.
"""

from __future__ import annotations

import functools
import hashlib
import json
import os
import shutil
import time
import uuid
from collections import Counter
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import cv2
import numpy as np
from sqlalchemy import select

from miner_core.acquire.download import Report
from miner_core.catalogue.db import open_catalogue
from miner_core.catalogue.filing import (
    ClusterRecord,
    ImageRecord,
    PoseRecord,
    ShapeRecord,
    ensure_run,
    file_cluster,
    file_images,
)
from miner_core.catalogue.lifecycle import RunTracker, record_failure, running
from miner_core.catalogue.models import Cluster, Image, Pose, Run, Shape, utcnow
from miner_core.errors import InputError, ShapeMinerError
from miner_core.features.masks import MASKERS, ResolvedMasker, compute_mask, resolve_masker
from miner_core.io.images import image_size, list_images, read_image
from miner_core.io.meshes import encode_mesh, load_mesh
from miner_core.pipeline import run_names
from miner_core.recon.report import ClusterReport
from miner_core.render.figures import turntable_pngs
from miner_core.settings import Settings
from miner_core.store.base import Store
from miner_core.store.schemes import open_store

if TYPE_CHECKING:
    from miner_core.features.backbones import ResolvedBackbone


def preflight(database_url: str, store_url: str) -> None:
    """Raise (naming the URL) unless the catalogue opens at the code's revision and the store takes a write."""
    open_catalogue(database_url)
    store = open_store(store_url)
    store.delete(store.put(f"preflight {uuid.uuid4()}".encode(), "preflight", ".txt"))  # unique: runs may overlap


def folder_fingerprint(*folders: Path | None) -> str:
    """A sha256 over the names, sizes and modification times (ns) of the files below ``folders`` (None
    skipped): a cache input that changes when an image or mask is added, removed or rewritten, without
    reading the files (the rule make and rsync use)."""
    h = hashlib.sha256()
    for folder in folders:
        if folder is None:
            continue
        h.update(f"{folder.resolve()}\0".encode())
        for p in sorted(q for q in folder.rglob("*") if q.is_file()):
            st = p.stat()
            h.update(f"{p.relative_to(folder)}\0{st.st_size}\0{st.st_mtime_ns}\n".encode())
    return h.hexdigest()


@functools.cache
def code_fingerprint() -> str:
    """A sha256 over the source of the installed :mod:`miner_core` (every ``.py`` file, by relative path):
    a cache input that changes with any change to the method code, which Prefect's ``TASK_SOURCE`` (the
    task function's own source only) would not see. Computed once per process (about 100 small files)."""
    root = package_root()
    h = hashlib.sha256()
    for p in sorted(root.rglob("*.py")):
        h.update(f"{p.relative_to(root)}\0".encode())
        h.update(p.read_bytes())
    return h.hexdigest()


def package_root() -> Path:
    """The folder of the installed :mod:`miner_core` package, whose sources :func:`code_fingerprint` hashes."""
    import miner_core

    return Path(miner_core.__file__).resolve().parent


@dataclass(frozen=True)
class PreparedMasks:
    """What the mask stage wrote: the folder of masks (``<stem>.png``, 255 = object), the images refused
    ``[{file, reason}]``, the fallback taken to get the mask method (as dicts), and how many masks each source
    gave (``{"alpha": n, "u2net": m}``)."""

    folder: Path
    refused: list[dict[str, str]]
    fallbacks: list[dict[str, Any]]
    sources: dict[str, int]


def prepare_masks(
    images_dir: Path,
    run_dir: Path,
    mask_method: str,
    mask_options: dict[str, Any],
    strict: bool,
    progress: Callable[[int, int], None] | None = None,
    cutouts: bool = True,
) -> PreparedMasks:
    """Write a mask per image: its own cut-out when it has one and ``cutouts`` (no model is loaded for a folder
    of cut-outs; never with the ``provided`` method), else computed with ``mask_method`` (resolved, with its
    fallback, at the first image that needs it). ``progress(done, total)`` after each image."""
    MASKERS.get(mask_method)  # an unknown name fails here, even when every image brings its cut-out
    cutouts = cutouts and mask_method != "provided"  # a provided mask folder wins
    rm: ResolvedMasker | None = None
    out = run_dir / "masks"
    out.mkdir(parents=True, exist_ok=True)
    refused = []
    sources: Counter[str] = Counter()
    paths = list_images(images_dir)
    for n, p in enumerate(paths):
        if progress is not None and n:
            progress(n, len(paths))
        try:
            rgb, cut = read_image(p)
        except InputError as e:
            refused.append({"file": p.name, "reason": e.problem})
            continue
        if not cutouts:
            cut = None
        if cut is None and rm is None:
            rm = resolve_masker(mask_method, strict=strict, **mask_options)
        try:
            outcome = compute_mask(rm.masker if rm is not None else None, rgb, p.name, cut)
        except InputError as e:
            refused.append({"file": p.name, "reason": e.problem})
            continue
        if outcome.mask is None:
            refused.append({"file": p.name, "reason": str(outcome.reason)})
            continue
        sources[outcome.source] += 1
        cv2.imwrite(str(out / f"{p.stem}.png"), outcome.mask.astype(np.uint8) * 255)
    if progress is not None:
        progress(len(paths), len(paths))
    fallbacks = [asdict(rm.fallback)] if rm is not None and rm.fallback is not None else []
    return PreparedMasks(out, refused, fallbacks, dict(sorted(sources.items())))


def cluster_folder(run_dir: Path, cluster_id: int, files: list[str], images_dir: Path, masks_dir: Path) -> Path:
    """``run_dir/clusters/<id>/{images,masks}`` holding links (copies where links fail) to the cluster's files."""
    base = run_dir / "clusters" / f"{cluster_id:03d}"
    for sub, src_dir, names in (
        ("images", images_dir, files),
        ("masks", masks_dir, [f"{Path(f).stem}.png" for f in files]),
    ):
        d = base / sub
        if d.exists():
            shutil.rmtree(d)
        d.mkdir(parents=True)
        for n in names:
            src = (src_dir / n).resolve()
            try:
                os.symlink(src, d / n)
            except OSError:
                shutil.copy2(src, d / n)
    return base


def file_run(
    database_url: str,
    store_url: str,
    run_name: str,
    source_kind: str,
    images_dir: Path,
    grouping: dict[str, Any],
    results: dict[int, dict[str, Any]],
    accept_max_loss: float,
    prompt: str | None = None,
    settings: dict[str, Any] | None = None,
    accept_max_disagreeing: float = 1.0,
    accept_max_asymmetry: float = float("inf"),
) -> dict[str, Any]:
    """File the run (see the module docstring); ``results`` maps cluster id -> reconstruction outcome
    (``{"out": dir, "report": {...}}`` or ``{"error": reason}``). Returns the run summary."""
    from miner_core import __version__

    factory = open_catalogue(database_url)
    store = open_store(store_url)
    run_id = ensure_run(
        factory,
        run_name,
        source_kind,
        prompt=prompt,
        source=str(images_dir),
        settings=settings,
        versions={"shapeminer": __version__},
    )
    acquired = acquisition_report(images_dir) if source_kind == "prompt" else None
    recs, sha = image_records(images_dir, grouping, store, acquired)
    file_images(factory, run_id, recs)
    stem_to_file = {Path(f).stem: f for f in sha}
    shapes = accepted = 0
    for c in grouping["clusters"]:
        res = results.get(c["id"], {})
        shape = None
        if "report" in res:
            report = ClusterReport.model_validate(res["report"])  # a task's result: JSON again
            shape = shape_record(Path(res["out"]), report, {st: sha[f] for st, f in stem_to_file.items()},
                                 accept_max_loss, accept_max_disagreeing, accept_max_asymmetry)  # fmt: skip
            shapes += 1
            accepted += int(shape.accepted)
        file_cluster(
            factory, store, run_id, ClusterRecord(c["id"], grouping["threshold"], [sha[f] for f in c["files"]], shape)
        )
    failed = {str(k): v["error"] for k, v in results.items() if "error" in v}
    counts = {"images": len(recs), "clusters": len(grouping["clusters"]), "shapes": shapes, "accepted": accepted}
    with factory() as s, s.begin():
        run = s.scalars(select(Run).where(Run.id == run_id)).one()
        run.status, run.ended_at = "succeeded", utcnow()
        run.counts = {**counts, "reconstruction_failures": failed,
                      **({"acquisition": acquisition_yields(images_dir, acquired)} if acquired else {})}  # fmt: skip
        run.fallbacks = grouping.get("fallbacks", [])
    return {"run": run_name, **counts, "failed_clusters": failed}


def image_records(
    images_dir: Path, grouping: dict[str, Any], store: Store, acquired: Report | None
) -> tuple[list[ImageRecord], dict[str, str]]:
    """The catalogue rows of the run's images (each ok image put in the store under its content key, with its
    width and height, the pixel frame of its pose; a prompt run's image with its URL, caption, licence and
    attribution) and each file's sha256."""
    origin = {Path(r.path).name: r for r in acquired.items.values() if r.path} if acquired else {}
    sha: dict[str, str] = {}
    recs = []
    for im in grouping["images"]:
        p = images_dir / im["file"]
        if not p.is_file():
            continue
        data = p.read_bytes()  # read once: hashed for the row, put in the store under the same content key
        sha[im["file"]] = hashlib.sha256(data).hexdigest()
        status, reason = ("skipped", im["skipped"]) if im.get("skipped") else ("ok", None)
        key = store.put(data, "images", p.suffix.lower()) if status == "ok" else None
        w, h = image_size(p) if status == "ok" else (None, None)  # the pixel frame of its pose
        got = origin.get(im["file"])
        recs.append(
            ImageRecord(source=got.url if got else str(p.resolve()), sha256=sha[im["file"]], store_key=key,
                        width=w, height=h, status=status, reason=reason, caption=got.caption if got else None,
                        licence=got.licence if got else None, attribution=got.attribution if got else None)
        )  # fmt: skip
    return recs, sha


def rejection_reason(
    loss: float,
    views_disagreeing: float | None,
    accept_max_loss: float,
    accept_max_disagreeing: float,
    mirror_asymmetry: float | None = None,
    accept_max_asymmetry: float = float("inf"),
) -> str | None:
    """Why a shape with reprojection ``loss``, ``views_disagreeing`` (share of its views) and
    ``mirror_asymmetry`` (:mod:`miner_core.recon.symmetry`; either None when not measured) is not accepted,
    or None when it is."""
    if loss > accept_max_loss:
        return f"reprojection loss {loss:.4g} above {accept_max_loss:g}"
    if mirror_asymmetry is not None and mirror_asymmetry > accept_max_asymmetry:
        return (
            f"not mirror-symmetric: asymmetry {mirror_asymmetry:.4f} about its best mirror plane "
            f"(at most {accept_max_asymmetry:g}; wrong cameras carve lopsided shapes)"
        )
    if views_disagreeing is not None and views_disagreeing > accept_max_disagreeing:
        return (
            f"{views_disagreeing:.0%} of its views disagree with the hull of the others "
            f"(at most {accept_max_disagreeing:.0%})"
        )
    return None


def held_asymmetry(mirror_asymmetry: float | None, camera_source: str | None) -> float | None:
    """The asymmetry :func:`rejection_reason` holds a shape to: its ``mirror_asymmetry`` when its cameras came
    from co-part keypoints (``camera_source``, its report's ``init.source``), else None. The check guards
    against the co-part keypoints' wrong cameras, which fit every silhouette; point tracks and given cameras
    come from the object's own points, and real objects are only nearly symmetric (the middlebury dino mined
    from its tracks: F1 0.946 against its hull, asymmetry 0.0219)."""
    return mirror_asymmetry if camera_source == "copart" else None


def camera_sources(data_dir: Path, run_name: str) -> dict[int, str]:
    """Each reconstructed cluster of the run ``run_name`` (its folder under ``data_dir``) -> where its cameras
    came from (its report's ``init.source``: ``copart``, ``points`` or ``cameras``); a cluster that was not
    reconstructed has no report and no entry."""
    clusters = run_names.run_dir(data_dir, run_name) / "clusters"
    return {
        int(rep.parent.parent.name): ClusterReport.model_validate_json(rep.read_text()).init.source
        for rep in sorted(clusters.glob("*/out/report.json"))
    }


def shape_record(
    out: Path, report: ClusterReport, sha_of_stem: dict[str, str], accept_max_loss: float,
    accept_max_disagreeing: float = 1.0, accept_max_asymmetry: float = float("inf"),
) -> ShapeRecord:  # fmt: skip
    """The catalogue row of a reconstructed cluster's shape from its outputs in ``out`` (mesh, cameras) and
    its report; accepted unless :func:`rejection_reason` gives a reason, which the row keeps."""
    mesh = load_mesh(out / "mesh.ply")
    cams = json.loads((out / "cameras.json").read_text())["images"]
    poses = []
    for e in cams:
        score = report.image(e["file"])
        loss, miss = (score.reprojection_loss, score.one_minus_iou) if score else (None, None)
        poses.append(PoseRecord(sha_of_stem[e["file"]], e["R"], e["t"], e["K"], loss, miss))
    loss = report.cluster.reprojection_loss
    c = report.cluster
    checked = held_asymmetry(c.mirror_asymmetry, report.init.source)
    reason = rejection_reason(loss, c.views_disagreeing, accept_max_loss, accept_max_disagreeing, checked,
                              accept_max_asymmetry)  # fmt: skip
    return ShapeRecord(
        meshes={f: encode_mesh(mesh, f) for f in ("glb", "ply")},
        reprojection_loss=loss,
        one_minus_iou=report.cluster.one_minus_iou,
        accepted=reason is None,
        views_disagreeing=report.cluster.views_disagreeing,
        rejected_reason=reason,
        mirror_asymmetry=report.cluster.mirror_asymmetry,
        field_backend=report.field_backend,
        thumbnails=turntable_pngs(mesh, 128, 4),
        timings=report.timings_s.model_dump(),
        poses=poses,
        left_out={sha_of_stem[lo.file]: lo.reason for lo in report.init.left_out if lo.file in sha_of_stem},
    )


def acquisition_report(images_dir: Path) -> Report | None:
    """The downloader's report of a prompt run whose images are ``images_dir`` (``acquired/images``; the
    report is ``acquired/report.json``), or None when there is none."""
    path = images_dir.parent / "report.json"
    return Report.load(path) if path.is_file() else None


def acquisition_yields(images_dir: Path, report: Report) -> dict[str, Any]:
    """Each source's yield of a prompt run: ``acquired/acquisition.json`` (quota asked, images named, statuses,
    error; written by the acquisition task), else the report's statuses per source."""
    path = images_dir.parent / "acquisition.json"
    if path.is_file():
        return dict(json.loads(path.read_text()).get("sources", {}))
    return dict(report.counts_by_source())


def fail_run(
    database_url: str,
    run_name: str,
    source_kind: str,
    stage: str,
    reason: str,
    prompt: str | None = None,
    settings: dict[str, Any] | None = None,
    counts: dict[str, Any] | None = None,
) -> None:
    """Record run ``run_name`` as ``failed`` at ``stage`` with ``reason`` (created when new), so that a run that
    ends early -- a prompt whose sources answered nothing -- is seen failed with why, not missing or
    ``succeeded`` with zero images. ``counts`` (e.g. the acquisition yield per source) are kept with it."""
    from miner_core import __version__

    factory = open_catalogue(database_url)
    ensure_run(factory, run_name, source_kind, prompt=prompt, settings=settings, versions={"shapeminer": __version__})
    record_failure(factory, run_name, stage, reason, counts)


def export_manifest(database_url: str, store_url: str, run_name: str, out: Path) -> dict[str, Any]:
    """The run as JSON (docs/design.md): images with cluster, pose and error (or why the reconstruction left
    them out); clusters with their shape, whose
    mesh is also written next to the manifest (``mesh_path``) and named by its store URI (``mesh_uri``)."""
    factory = open_catalogue(database_url)
    store = open_store(store_url)
    mesh_dir = out.parent / f"{out.stem}_meshes"
    with factory() as s:
        run = s.scalars(select(Run).where(Run.name == run_name)).one_or_none()
        if run is None:
            raise InputError(f"run {run_name}", "no such run in the catalogue")
        clusters = list(s.scalars(select(Cluster).where(Cluster.run_id == run.id).order_by(Cluster.label)))
        label_of = {c.id: c.label for c in clusters}
        images = list(s.scalars(select(Image).where(Image.run_id == run.id).order_by(Image.id)))
        shapes = {
            sh.cluster_id: sh for sh in s.scalars(select(Shape).where(Shape.cluster_id.in_([c.id for c in clusters])))
        }
        poses = {
            p.image_id: p for p in s.scalars(select(Pose).where(Pose.shape_id.in_([sh.id for sh in shapes.values()])))
        }
        left_out = {sha: why for sh in shapes.values() for sha, why in (sh.left_out or {}).items()}
        img_rows = []
        for im in images:
            p = poses.get(im.id)
            img_rows.append(
                {
                    "id": im.id,
                    "file": Path(im.source).name,
                    "source": im.source,
                    "width": im.width,
                    "height": im.height,
                    "status": im.status,
                    "reason": im.reason,
                    "cluster": label_of.get(im.cluster_id) if im.cluster_id is not None else None,
                    "pose": {"R": p.R, "t": p.t, "K": p.K} if p is not None else None,
                    "reprojection_error": p.reprojection_loss if p is not None else None,
                    "left_out": left_out.get(im.sha256),  # why its cluster's reconstruction left it out
                }
            )
        cl_rows = []
        for c in clusters:
            sh = shapes.get(c.id)
            shape = None
            if sh is not None:
                key = sh.mesh_keys.get("glb") or next(iter(sh.mesh_keys.values()))
                mesh_dir.mkdir(parents=True, exist_ok=True)
                path = mesh_dir / f"shape_{sh.id}{Path(key).suffix}"
                path.write_bytes(store.get(key))
                shape = {
                    "id": sh.id,
                    "mesh_path": str(path.resolve()),
                    "mesh_uri": f"{store_url.rstrip('/')}/{key}",
                    "reprojection_error": sh.reprojection_loss,
                    "views_disagreeing": sh.views_disagreeing,
                    "mirror_asymmetry": sh.mirror_asymmetry,
                    "accepted": sh.accepted,
                    "rejected_reason": sh.rejected_reason,
                }
            cl_rows.append(
                {"id": c.label, "images": [i["id"] for i in img_rows if i["cluster"] == c.label], "shape": shape}
            )
        manifest = {
            "run": {
                "name": run.name,
                "source_kind": run.source_kind,
                "prompt": run.prompt,
                "source": run.source,
                "status": run.status,
                "counts": run.counts,
                "fallbacks": run.fallbacks,
            },
            "images": img_rows,
            "clusters": cl_rows,
        }
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + ".tmp")
    tmp.write_text(json.dumps(manifest, indent=1))
    tmp.replace(out)
    return manifest


def reconstruct_one(
    run_dir: Path,
    cluster_id: int,
    files: list[str],
    images_dir: Path,
    masks_dir: Path,
    settings: Settings,
    iters: int,
    backbone: ResolvedBackbone,
) -> dict[str, Any]:
    """One cluster end to end (:func:`cluster_folder`, then
    :func:`~miner_core.recon.cluster_reconstruction.reconstruct_cluster` with ``backbone``'s co-part keypoints): returns
    ``{"out": dir, "report": {...}}``, or ``{"error": reason}`` -- a failed cluster is recorded, the run
    goes on -- each with ``seconds`` (wall time) and the ``device`` it ran on."""
    from miner_core.features.backbones import resolve_backbone
    from miner_core.recon.cluster_reconstruction import reconstruct_cluster
    from miner_core.recon.optimize import ReconConfig

    t0 = time.perf_counter()
    base = cluster_folder(run_dir, cluster_id, files, images_dir, masks_dir)
    fallbacks = [asdict(backbone.fallback)] if backbone.fallback is not None else []
    spare = None  # the keypoints' fallback backbone: an unknown name fails the run here, not each cluster
    if settings.keypoint_fallback and settings.keypoint_fallback != backbone.backbone.name:
        spare = resolve_backbone(settings.keypoint_fallback, None, settings.weights_dir, settings.resolved_device(),
                                 strict=True).backbone  # fmt: skip
    cfg = ReconConfig(iters=iters, seed=settings.seed, device=settings.device)
    ran = {"device": settings.resolved_device()}
    try:
        res = reconstruct_cluster(base / "images", base / "out", cfg, masks_dir=base / "masks",
                                  backbone=backbone.backbone, fallbacks=fallbacks,
                                  camera_prior=settings.camera_prior, pose_search=settings.pose_search,
                                  max_side=settings.recon_max_side, keypoint_source=settings.tracks,
                                  keypoint_fallback=spare)  # fmt: skip
    except ShapeMinerError as e:
        return {"error": str(e), "seconds": time.perf_counter() - t0, **ran}
    return {"out": str(base / "out"), "report": res.report.to_json(), "seconds": time.perf_counter() - t0, **ran}


def mine_sequential(
    images_dir: Path,
    masks_dir: Path | None,
    run_name: str,
    settings: Settings,
    min_size: int = 5,
    iters: int = 800,
    progress: Callable[[str, int, int], None] | None = None,
) -> dict[str, Any]:
    """The mining flow's stages one after the other in this process, without Prefect (benchmarks and
    scripts; the service runs :mod:`flows.mining`, which composes the same functions as tasks), with the same
    lifecycle in the catalogue: the run ``running`` from its start with a heartbeat, each stage's progress and
    seconds, ``failed`` at the stage that raised. Returns the run summary of :func:`file_run`."""
    from miner_core import __version__

    factory = open_catalogue(settings.database_url)

    def report(stage: str, done: int, total: int) -> None:
        if progress:
            progress(stage, done, total)

    with running(factory, run_name, "folder", settings.heartbeat_s, source=str(images_dir),
                 settings=settings.without_secrets(), versions={"shapeminer": __version__}) as track:  # fmt: skip
        return _mine_stages(images_dir, masks_dir, run_name, settings, min_size, iters, track, report)


def _mine_stages(
    images_dir: Path,
    masks_dir: Path | None,
    run_name: str,
    settings: Settings,
    min_size: int,
    iters: int,
    track: RunTracker,
    progress: Callable[[str, int, int], None],
) -> dict[str, Any]:
    """The stages of :func:`mine_sequential`, each bracketed by ``track``."""
    from miner_core.features.backbones import resolve_backbone
    from miner_core.features.clusterers import ClusterConfig
    from miner_core.features.grouping import group_folder
    from miner_core.features.rigid_groups import RigidGroupConfig

    run_dir = run_names.run_dir(settings.data_dir, run_name)
    preflight(settings.database_url, settings.store_url)
    fallbacks: list[dict[str, Any]] = []
    n_images = len(list_images(images_dir))
    track.begin("masks", total=n_images)
    refused: list[dict[str, str]] = []
    sources: dict[str, int] = {}
    if masks_dir is None:
        mask_opts = settings.mask_options()
        pm = prepare_masks(images_dir, run_dir, settings.mask_method, mask_opts, settings.strict,
                           track.callback("masks"), cutouts=settings.cutout_masks)  # fmt: skip
        masks_dir, refused, fallbacks, sources = pm.folder, pm.refused, pm.fallbacks, pm.sources
    track.end("masks", done=n_images - len(refused), refused=len(refused), **sources_counts(sources))
    device = settings.resolved_device()
    track.begin("group", total=n_images)
    embedded = track.callback("group")

    def grouping_progress(stage: str, done: int, total: int) -> None:
        progress(stage, done, total)
        if stage == "embed":
            embedded(done, total)

    g = group_folder(images_dir, mask_dir=masks_dir, backbone=settings.backbone, weights_dir=settings.weights_dir,
                     device=device, strict=settings.strict, cluster=ClusterConfig(min_size=min_size),
                     seed=settings.seed, progress=grouping_progress,
                     register=RigidGroupConfig() if settings.merge_registered else None).to_json()  # fmt: skip
    g["fallbacks"] = [*fallbacks, *g["fallbacks"]]
    counts = group_counts(g, min_size)
    track.end("group", **counts)
    rb = resolve_backbone(g["backbone"], None, settings.weights_dir, device, strict=settings.strict)
    results: dict[int, dict[str, Any]] = {}
    track.begin("reconstruct", total=len(g["clusters"]), unit="clusters")
    for n, c in enumerate(g["clusters"]):
        results[c["id"]] = reconstruct_one(run_dir, c["id"], c["files"], images_dir, masks_dir, settings, iters, rb)
        progress("reconstruct", n + 1, len(g["clusters"]))
        track.advance("reconstruct", n + 1)
    track.end("reconstruct", done=sum(1 for r in results.values() if "error" not in r),
              clusters=cluster_timings(results))  # fmt: skip
    track.begin("file", total=len(g["clusters"]), unit="clusters")
    summary = file_run(settings.database_url, settings.store_url, run_name, "folder", images_dir, g, results,
                       settings.accept_max_loss, settings=settings.without_secrets(),
                       accept_max_disagreeing=settings.accept_max_disagreeing,
                       accept_max_asymmetry=settings.accept_max_asymmetry)  # fmt: skip
    track.end("file", done=len(g["clusters"]))
    return with_group_note(summary, counts)


def sources_counts(sources: dict[str, int]) -> dict[str, int]:
    """The masks stage's counts in ``runs.stages`` by source: ``from_alpha`` (the images' own cut-outs) and
    ``computed`` (the mask method's)."""
    return {"from_alpha": sources.get("alpha", 0), "computed": sum(v for k, v in sources.items() if k != "alpha")}


def group_counts(grouping: dict[str, Any], min_size: int) -> dict[str, Any]:
    """The group stage's counts in ``runs.stages`` from a grouping's JSON: images used of all, the clusters
    found and how many of them the rigid groups merged from two or more, and, when it found none, why
    (``no_clusters``, :func:`~miner_core.features.grouping.no_cluster_reason`): a run that files nothing
    says so on its page and in its summary (and the flow logs it)."""
    from miner_core.features.grouping import no_cluster_reason

    merged = (grouping.get("rigid_groups") or {}).get("merged", [])
    counts: dict[str, Any] = {"done": sum(1 for im in grouping["images"] if not im.get("skipped")),
                              "total": len(grouping["images"]), "clusters_found": len(grouping["clusters"]),
                              "clusters_merged": len(merged)}  # fmt: skip
    reason = no_cluster_reason(grouping, min_size)
    if reason:
        counts["no_clusters"] = reason
    return counts


def with_group_note(summary: dict[str, Any], counts: dict[str, Any]) -> dict[str, Any]:
    """A run's summary with its group stage's ``no_clusters`` reason (:func:`group_counts`) when it has one."""
    return {**summary, "no_clusters": counts["no_clusters"]} if "no_clusters" in counts else dict(summary)


def cluster_timings(results: dict[int, dict[str, Any]]) -> dict[str, dict[str, Any]]:
    """Per cluster id (as text): the seconds its reconstruction took, the device, whether it succeeded (what
    the reconstruct stage keeps in ``runs.stages``)."""
    return {str(k): {"seconds": r.get("seconds"), "device": r.get("device"), "ok": "error" not in r}
            for k, r in sorted(results.items())}  # fmt: skip
