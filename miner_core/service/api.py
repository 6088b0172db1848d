"""The JSON API: shapes (paged, filtered, sorted), one shape with its images and poses, meshes and
thumbnails from the store, clusters, runs, statistics, health, readiness, metrics, and the two writes
(reviews, starting a run) behind the bearer token. Handlers are plain functions run in the thread pool.

Every id is a positive 32-bit integer and never becomes a path: objects are fetched by the content keys
the catalogue rows hold. Errors are ``{"detail": ...}``: 404 for what does not exist, 422 for what is
malformed, 401 / 403 for writes without (or with a wrong) token or when writes are disabled, 429 when
too many runs started through the API are in progress, 503 when the catalogue or the store does not answer.
Listings are paged (``limit`` at most :data:`MAX_PAGE`, ``offset``) and say their ``total``.
"""

from __future__ import annotations

import math
from typing import Annotated, Any, Literal

import trimesh
from fastapi import APIRouter, Depends, HTTPException, Path, Query, Response
from sqlalchemy import select, text

from miner_core.acquire.mix import parse_source_mix
from miner_core.catalogue import queries
from miner_core.catalogue.models import Shape
from miner_core.errors import InputError, ShapeMinerError
from miner_core.io import meshes as mesh_io
from miner_core.io.meshes import decode_mesh
from miner_core.pipeline.run_names import default_run_name
from miner_core.render.overlay import overlay_png
from miner_core.service.auth import require_writer
from miner_core.service.context import ServiceContext, get_ctx
from miner_core.service.launcher import (
    RUN_ROOTS_VAR,
    FolderRefused,
    LaunchError,
    RunConflict,
    RunRequest,
    confine_folder,
    run_root_list,
)
from miner_core.service.redact import (
    plain_text,
    public_reason,
    public_reason_counts,
    public_source,
    scrub,
    scrub_text,
)
from miner_core.service.schemas import (
    MAX_ID,
    MAX_PAGE,
    PROBLEM_JSON,
    TEXT_PATTERN,
    ClusterDetail,
    FolderRunIn,
    Health,
    Problem,
    Ready,
    ReviewIn,
    ReviewOut,
    RunDetail,
    RunIn,
    RunList,
    RunStarted,
    ShapeDetail,
    ShapeList,
    Stats,
)

router = APIRouter()
Ctx = Annotated[ServiceContext, Depends(get_ctx)]
IdPath = Annotated[int, Path(ge=1, le=MAX_ID)]
NOT_FOUND: dict[int | str, dict[str, Any]] = {404: {"model": Problem, "description": "No such object"}}
BIN_ERRORS: dict[int | str, dict[str, Any]] = {404: PROBLEM_JSON[404], 422: PROBLEM_JSON[422]}
MESH_TYPES = {"glb": "model/gltf-binary", "ply": "application/octet-stream", "obj": "text/plain; charset=utf-8"}
IMAGE_TYPES = {".jpg": "image/jpeg", ".jpeg": "image/jpeg", ".png": "image/png", ".webp": "image/webp",
               ".bmp": "image/bmp", ".tif": "image/tiff", ".tiff": "image/tiff"}  # fmt: skip
BINARY = {"schema": {"type": "string", "format": "binary"}}
PNG = {"content": {"image/png": BINARY}, "description": "PNG image"}


def _missing(what: str) -> HTTPException:
    return HTTPException(404, f"{what} not found")


def list_page(ctx: ServiceContext, q: queries.ShapeQuery) -> dict[str, Any]:
    """A :class:`ShapeList` as a dict (shared by the API and the gallery)."""
    try:
        page = queries.page_shapes(ctx.factory, q)
    except InputError as e:
        raise HTTPException(422, str(e)) from None
    items = [
        {"id": r.id, "run": r.run, "prompt": r.prompt, "cluster": r.cluster, "images": r.images,
         "reprojection_loss": r.reprojection_loss, "one_minus_iou": r.one_minus_iou, "accepted": r.accepted,
         "field_backend": r.field_backend, "formats": r.formats, "created_at": c, "url": f"/api/shapes/{r.id}",
         "thumbnail_url": f"/api/shapes/{r.id}/thumbnail.png"}
        for r, c in zip(page.items, page.created, strict=True)
    ]  # fmt: skip
    return {"items": items, "total": page.total, "limit": q.limit, "offset": q.offset if q.cursor is None else 0,
            "next_cursor": page.next_cursor}  # fmt: skip


D_PROMPT = "Runs whose prompt contains this text (case-insensitive, literal)."
D_ACCEPTED = "Only accepted (true) or only not accepted (false) shapes."
D_MAX_ERROR = "Largest converged reprojection loss."
D_SORT = "error: best first; date: oldest filed first; a leading '-' reverses."
D_CURSOR = "next_cursor of the previous page (wins over offset)."


@router.get("/api/shapes", response_model=ShapeList, tags=["shapes"], responses={422: {"model": Problem}})
def get_shapes(
    ctx: Ctx,
    prompt: Annotated[str | None, Query(max_length=200, pattern=TEXT_PATTERN, description=D_PROMPT)] = None,
    run: Annotated[str | None, Query(max_length=200, pattern=TEXT_PATTERN, description="Only this run.")] = None,
    accepted: Annotated[bool | None, Query(description=D_ACCEPTED)] = None,
    max_error: Annotated[float | None, Query(ge=0, le=1e9, allow_inf_nan=False, description=D_MAX_ERROR)] = None,
    sort: Annotated[Literal["error", "-error", "date", "-date"], Query(description=D_SORT)] = "error",
    limit: Annotated[int, Query(ge=1, le=MAX_PAGE, description=f"Page size (at most {MAX_PAGE}).")] = 50,
    offset: Annotated[int, Query(ge=0, le=10**9, description="Rows to skip (ignored with a cursor).")] = 0,
    cursor: Annotated[str | None, Query(max_length=400, pattern=r"^[A-Za-z0-9_-]+$", description=D_CURSOR)] = None,
) -> dict[str, Any]:
    """Shapes matching every filter given, one page at a time, with the total count."""
    q = queries.ShapeQuery(prompt, run, accepted, max_error, sort, limit, offset, cursor)
    return list_page(ctx, q)


def shape_view(ctx: ServiceContext, shape_id: int) -> dict[str, Any]:
    """A :class:`ShapeDetail` as a dict (shared by the API and the gallery)."""
    try:
        d = queries.shape_detail(ctx.factory, shape_id)
    except InputError:
        raise _missing(f"shape {shape_id}") from None
    reviews = d["reviews"]
    formats = sorted({*d["mesh_keys"], "glb", "ply", "obj"}) if d["mesh_keys"] else []
    images = []
    for p in d["poses"]:
        stored = bool(p["image_key"])
        images.append(
            {"image_id": p["image_id"], "file": public_source(p["image"]), "width": p["width"], "height": p["height"],
             "R": p["R"], "t": p["t"], "K": p["K"], "reprojection_loss": p["reprojection_loss"],
             "one_minus_iou": p["one_minus_iou"], "caption": p["caption"], "licence": p["licence"],
             "attribution": plain_text(p["attribution"]),
             "image_url": f"/api/images/{p['image_id']}/content" if stored else None,
             "overlay_url": f"/api/shapes/{shape_id}/images/{p['image_id']}/overlay.png" if stored else None}
        )  # fmt: skip
    cl = d["cluster"]
    return {
        "id": d["id"], "run": d["run"], "prompt": d["prompt"],
        "cluster": {**cl, "url": f"/api/clusters/{cl['id']}"},
        "reprojection_loss": d["reprojection_loss"], "one_minus_iou": d["one_minus_iou"], "accepted": d["accepted"],
        "views_disagreeing": d["views_disagreeing"], "mirror_asymmetry": d["mirror_asymmetry"],
        "rejected_reason": d["rejected_reason"],
        "field_backend": d["field_backend"], "formats": formats, "mesh_keys": d["mesh_keys"],
        "mesh_urls": {f: f"/api/shapes/{shape_id}/mesh.{f}" for f in formats},
        "thumbnail_urls": [f"/api/shapes/{shape_id}/thumbnails/{k}.png" for k in range(len(d["thumbnail_keys"]))],
        "timings": d["timings"] or {}, "metrics": d["metrics"], "created_at": d["created_at"],
        "images": images, "review": reviews[0] if reviews else None, "reviews": reviews,
        "left_out": [{"image_id": lo["image_id"], "file": public_source(lo["image"]), "reason": lo["reason"],
                      "image_url": f"/api/images/{lo['image_id']}/content" if lo["image_key"] else None}
                     for lo in d["left_out"]],
    }  # fmt: skip


@router.get("/api/shapes/{shape_id}", response_model=ShapeDetail, tags=["shapes"], responses=NOT_FOUND)
def get_shape(ctx: Ctx, shape_id: IdPath) -> dict[str, Any]:
    """One shape: scores, cluster, mesh and thumbnail URLs, every image with its pose and errors, reviews."""
    return shape_view(ctx, shape_id)


@router.get(
    "/api/shapes/{shape_id}/mesh.{fmt}",
    tags=["shapes"],
    response_class=Response,
    responses={
        200: {
            "content": {t: {"schema": {"type": "string", "format": "binary"}} for t in MESH_TYPES.values()},
            "description": "The mesh file",
        },
        **BIN_ERRORS,
    },
)
def get_mesh(ctx: Ctx, shape_id: IdPath, fmt: Literal["glb", "ply", "obj"]) -> Response:
    """The shape's mesh (GLB, PLY or OBJ) from the store; a format not stored is converted from one that is,
    exactly as ``shapeminer shapes export`` does, and the converted bytes are kept in a byte-bounded cache
    (``ServiceContext.converted``) keyed by shape, format and the source's store key."""
    data = mesh_file(ctx, shape_id, fmt)
    return Response(data, media_type=MESH_TYPES[fmt],
                    headers={"Content-Disposition": f'attachment; filename="shape_{shape_id}.{fmt}"'})  # fmt: skip


def convert_mesh(data: bytes, src_fmt: str, src_key: str, fmt: str) -> bytes:
    """A stored mesh file (``src_fmt``) as ``fmt``: the conversion of ``queries.shape_mesh_bytes`` and
    ``shapeminer shapes export`` (decode, then encode)."""
    return mesh_io.encode_mesh(mesh_io.decode_mesh(data, src_fmt, src_key), fmt)


def mesh_file(ctx: ServiceContext, shape_id: int, fmt: str) -> bytes:
    """The bytes of :func:`get_mesh`: the stored object when ``fmt`` is stored, else the conversion of the
    first stored format in sorted order, from the cache when it was made before; 404 when the shape or its
    mesh does not exist."""
    with ctx.factory() as s:
        keys = s.scalar(select(Shape.mesh_keys).where(Shape.id == shape_id))
    if not keys:
        raise _missing(f"mesh of shape {shape_id}")
    try:
        if fmt in keys:
            return bytes(ctx.store.get(keys[fmt]))
        src = sorted(keys)[0]
        src_key = keys[src]
        return ctx.converted.get(
            (shape_id, fmt, src_key), lambda: convert_mesh(ctx.store.get(src_key), src, src_key, fmt)
        )
    except InputError:
        raise _missing(f"mesh of shape {shape_id}") from None


def _thumbnail(ctx: ServiceContext, shape_id: int, frame: int) -> Response:
    try:
        keys = queries.shape_detail(ctx.factory, shape_id)["thumbnail_keys"]
    except InputError:
        raise _missing(f"shape {shape_id}") from None
    if frame >= len(keys):
        raise _missing(f"thumbnail {frame} of shape {shape_id}")
    try:
        data = ctx.store.get(keys[frame])
    except InputError:
        raise _missing(f"thumbnail {frame} of shape {shape_id}") from None
    return Response(data, media_type="image/png", headers={"Cache-Control": "public, max-age=300"})


@router.get("/api/shapes/{shape_id}/thumbnail.png", tags=["shapes"], response_class=Response,
            responses={200: PNG, **BIN_ERRORS})  # fmt: skip
def get_thumbnail(ctx: Ctx, shape_id: IdPath) -> Response:
    """The shape's first turntable frame (PNG)."""
    return _thumbnail(ctx, shape_id, 0)


@router.get("/api/shapes/{shape_id}/thumbnails/{frame}.png", tags=["shapes"], response_class=Response,
            responses={200: PNG, **BIN_ERRORS})  # fmt: skip
def get_thumbnail_frame(ctx: Ctx, shape_id: IdPath, frame: Annotated[int, Path(ge=0, le=63)]) -> Response:
    """One turntable frame of the shape (PNG)."""
    return _thumbnail(ctx, shape_id, frame)


def _mesh_for_overlay(ctx: ServiceContext, shape_id: int, keys: dict[str, str]) -> trimesh.Trimesh:
    fmt = "ply" if "ply" in keys else sorted(keys)[0]
    key = keys[fmt]
    mesh = ctx.meshes.get((shape_id, key), lambda: decode_mesh(ctx.store.get(key), fmt, key))
    assert isinstance(mesh, trimesh.Trimesh)
    return mesh


@router.get("/api/shapes/{shape_id}/images/{image_id}/overlay.png", tags=["shapes"], response_class=Response,
            responses={200: PNG, **BIN_ERRORS})  # fmt: skip
def get_overlay(ctx: Ctx, shape_id: IdPath, image_id: IdPath) -> Response:
    """The image with the shape's silhouette reprojected by the image's estimated camera drawn over it."""
    try:
        d = queries.shape_detail(ctx.factory, shape_id)
    except InputError:
        raise _missing(f"shape {shape_id}") from None
    pose = next((p for p in d["poses"] if p["image_id"] == image_id), None)
    if pose is None or not pose["image_key"] or not d["mesh_keys"]:
        raise _missing(f"image {image_id} of shape {shape_id}")

    def make() -> bytes:
        mesh = _mesh_for_overlay(ctx, shape_id, d["mesh_keys"])
        return overlay_png(ctx.store.get(pose["image_key"]), mesh, pose["R"], pose["t"], pose["K"])

    try:
        data = ctx.overlays.get((shape_id, image_id, pose["image_key"]), make)
    except InputError:
        raise _missing(f"image {image_id} of shape {shape_id}") from None
    return Response(data, media_type="image/png", headers={"Cache-Control": "public, max-age=300"})


@router.get(
    "/api/images/{image_id}/content",
    tags=["images"],
    response_class=Response,
    responses={200: {"content": {t: BINARY for t in sorted(set(IMAGE_TYPES.values()))}, "description": "An image"},
               **BIN_ERRORS},
)  # fmt: skip
def get_image(ctx: Ctx, image_id: IdPath) -> Response:
    """A catalogued image's bytes from the store."""
    try:
        key, _ = queries.image_object(ctx.factory, image_id)
        data = ctx.store.get(key)
    except InputError:
        raise _missing(f"image {image_id}") from None
    suffix = "." + key.rsplit(".", 1)[-1] if "." in key.rsplit("/", 1)[-1] else ""
    return Response(
        data, media_type=IMAGE_TYPES.get(suffix, "image/jpeg"), headers={"Cache-Control": "public, max-age=3600"}
    )


@router.get("/api/clusters/{cluster_id}", response_model=ClusterDetail, tags=["clusters"], responses=NOT_FOUND)
def get_cluster(ctx: Ctx, cluster_id: IdPath) -> dict[str, Any]:
    """One cluster: its run, label, threshold, size, member images and its shape."""
    try:
        d = queries.cluster_detail(ctx.factory, cluster_id)
    except InputError:
        raise _missing(f"cluster {cluster_id}") from None
    images = [{"id": im["id"], "file": public_source(im["source"]), "status": im["status"], "caption": im["caption"],
               "licence": im["licence"], "attribution": plain_text(im["attribution"]),
               "image_url": f"/api/images/{im['id']}/content" if im["status"] == "ok" else None}
              for im in d["images"]]  # fmt: skip
    sid = d["shape_id"]
    return {**{k: d[k] for k in ("id", "run", "prompt", "label", "threshold", "size")}, "shape_id": sid,
            "shape_url": f"/api/shapes/{sid}" if sid else None, "images": images}  # fmt: skip


D_LIMIT = f"Page size (at most {MAX_PAGE})."
D_OFFSET = "Rows to skip."
Limit = Annotated[int, Query(ge=1, le=MAX_PAGE, description=D_LIMIT)]
Offset = Annotated[int, Query(ge=0, le=10**9, description=D_OFFSET)]


def failure_text(failure: dict[str, Any] | None) -> str | None:
    """A failed run's ``{"stage", "reason"}`` as one line, paths scrubbed (None when it did not fail)."""
    if not failure:
        return None
    return scrub_text(f"{failure.get('stage', '?')}: {failure.get('reason', '')}")


HEADER_KEYS = ("name", "source_kind", "prompt", "status", "started_at", "ended_at", "duration_s", "stage", "stages",
               "heartbeat_at", "attempts", "flow_run_id")  # fmt: skip


def run_summary(ctx: ServiceContext, r: dict[str, Any]) -> dict[str, Any]:
    """A :class:`RunSummary` of a :func:`queries.list_runs` row (the source folder left out: a server path)."""
    return {**{k: r[k] for k in HEADER_KEYS}, "flow_run_url": ctx.flow_run_url(r["flow_run_id"]),
            "images": r["images"], "clusters": r["clusters"], "shapes": r["shapes"], "accepted": r["accepted"],
            "failed_clusters": r["failed_clusters"], "fallbacks": len(r["fallbacks"] or []),
            "failure": failure_text(r["failure"]), "url": f"/api/runs/{r['name']}"}  # fmt: skip


def runs_view(ctx: ServiceContext, limit: int = 50, offset: int = 0, status: str | None = None) -> list[dict[str, Any]]:
    """At most ``limit`` runs (of ``status`` when given) after ``offset``, newest first, with their counts;
    runs whose heartbeat stopped are marked crashed first."""
    ctx.sweep()
    return [run_summary(ctx, r) for r in queries.list_runs(ctx.factory, limit=limit, offset=offset, status=status)]


RunStatus = Literal["queued", "running", "succeeded", "failed", "crashed"]


@router.get("/api/runs", response_model=RunList, tags=["runs"], responses={422: {"model": Problem}})
def get_runs(
    ctx: Ctx,
    limit: Limit = 50,
    offset: Offset = 0,
    status: Annotated[RunStatus | None, Query(description="Only runs of this status.")] = None,
) -> dict[str, Any]:
    """The mining runs, newest first, one page at a time (at most ``limit``, :data:`MAX_PAGE` at most), with
    their status, stage progress and counts and the number of runs in all (of ``status`` when given). A
    running run whose heartbeat stopped for ``SHAPEMINER_HEARTBEAT_TIMEOUT_S`` is ``crashed``."""
    items = runs_view(ctx, limit, offset, status)
    return {"items": items, "total": queries.count_runs(ctx.factory, status), "limit": limit, "offset": offset}


def run_view(ctx: ServiceContext, name: str, limit: int = 50, offset: int = 0) -> dict[str, Any]:
    """A :class:`RunDetail` as a dict: paths scrubbed, at most ``limit`` images not used (after ``offset``),
    and their reasons as the public categories of :func:`~.redact.public_reason` (the catalogue keeps the
    recorded reasons, for the CLI and operators)."""
    ctx.sweep()
    try:
        d = queries.run_detail(ctx.factory, name, skipped_limit=limit, skipped_offset=offset)
    except InputError:
        raise _missing(f"run {name}") from None
    d["skipped"] = [
        {"file": public_source(x["source"]), "status": x["status"], "reason": public_reason(x["reason"])}
        for x in d["skipped"]
    ]
    d["skip_reasons"] = public_reason_counts(d["skip_reasons"])
    d["skipped_limit"], d["skipped_offset"] = limit, offset
    d["flow_run_url"] = ctx.flow_run_url(d["flow_run_id"])
    d["timings"]["reconstruction_s"] = {k: v for k, v in d["timings"]["reconstruction_s"].items() if math.isfinite(v)}
    for k in ("skipped", "skip_reasons", "fallbacks", "failed_clusters", "recorded_counts", "acquisition", "failure",
              "cluster_timings", "failure_kinds"):
        d[k] = scrub(d[k])
    return d


RunName = Annotated[str, Path(min_length=1, max_length=200, pattern=TEXT_PATTERN)]


@router.get("/api/runs/{name}", response_model=RunDetail, tags=["runs"],
            responses={**NOT_FOUND, 422: {"model": Problem}})  # fmt: skip
def get_run(
    ctx: Ctx,
    name: RunName,
    skipped_limit: Annotated[int, Query(ge=1, le=MAX_PAGE, description="Images not used per page.")] = 50,
    skipped_offset: Annotated[int, Query(ge=0, le=10**9, description="Images not used to skip.")] = 0,
) -> dict[str, Any]:
    """One run: status, counts, timings, fallbacks used, failed clusters, the images not used with their
    reasons (one page: ``skipped_limit``, at most :data:`MAX_PAGE`, after ``skipped_offset``; ``skipped_total``
    in all) and their count per reason. Reasons that would reveal the miner's network (which hosts resolve,
    refuse or time out) are given as categories: ``blocked by the download guard``, ``network error``."""
    return run_view(ctx, name, skipped_limit, skipped_offset)


@router.get("/api/stats", response_model=Stats, tags=["stats"])
def get_stats(ctx: Ctx) -> dict[str, Any]:
    """Per prompt: runs, images, clusters, shapes, accepted and the histogram of the shapes' reprojection loss."""
    return {"prompts": queries.catalogue_stats(ctx.factory)}


@router.post(
    "/api/shapes/{shape_id}/review",
    response_model=ReviewOut,
    status_code=201,
    tags=["writes"],
    dependencies=[Depends(require_writer)],
    responses={400: {"model": Problem}, 401: {"model": Problem}, 403: {"model": Problem}, **NOT_FOUND},
)
def post_review(ctx: Ctx, shape_id: IdPath, body: ReviewIn) -> dict[str, Any]:
    """Record a review of the shape (accept or reject, with a note) at the current time."""
    try:
        return queries.add_review(ctx.factory, shape_id, body.decision, body.note)
    except InputError:
        raise _missing(f"shape {shape_id}") from None


RETRY_AFTER_S = 60  # what a 429 of POST /api/runs asks the client to wait, seconds
RETRY_AFTER = {"Retry-After": {"description": "Seconds to wait before trying again.", "schema": {"type": "integer"}}}


@router.post(
    "/api/runs",
    response_model=RunStarted,
    status_code=202,
    tags=["writes"],
    dependencies=[Depends(require_writer)],
    responses={
        400: {"model": Problem},
        401: {"model": Problem, "description": "Missing or wrong bearer token"},
        403: {"model": Problem, "description": f"Writes disabled, or the folder is not under {RUN_ROOTS_VAR}"},
        409: {"model": Problem, "description": "A run of that name is running"},
        422: {"model": Problem, "description": "Invalid body, or the folder under the run roots does not exist"},
        429: {"model": Problem, "description": "SHAPEMINER_API_MAX_RUNS runs are in progress", "headers": RETRY_AFTER},
        503: {"model": Problem, "description": "The launcher (Prefect) did not answer"},
    },
)
def post_run(ctx: Ctx, body: RunIn) -> dict[str, Any]:
    """Start a mining run through its Prefect deployment, or in the background when no Prefect server is
    configured; answers at once with the run's name.

    A folder run's ``folder`` (and ``masks``) must be an absolute path that resolves, symlinks followed, to
    a folder equal to or below one of ``SHAPEMINER_RUN_ROOTS`` on the service's machine; the launcher is
    given the resolved path. Outside the roots, or with no roots configured, the answer is 403 (the message
    names the setting, never a server path, and is the same whether the path exists or not); a missing
    folder inside a root is 422.

    At most ``SHAPEMINER_API_MAX_RUNS`` runs started through the API may be in progress at once; one more
    is answered 429 with ``Retry-After``. In progress is the launcher's own count: for ``prefect``, the
    flow runs this API tagged ``shapeminer-api`` that Prefect holds as scheduled, pending, running, paused
    or cancelling (shared by every service process); for ``subprocess``, the mining processes this service
    process started that have not exited (a run left ``running`` by a killed process does not count)."""
    if isinstance(body, FolderRunIn):
        roots = run_root_list(ctx.settings)
        try:
            folder = confine_folder(roots, body.folder, "folder")
            masks = confine_folder(roots, body.masks, "masks") if body.masks is not None else None
        except FolderRefused as e:
            raise HTTPException(403, str(e)) from None
        except InputError as e:
            raise HTTPException(422, f"{e.source}: {e.problem}") from None
        req = RunRequest(name=body.name, folder=folder, masks=masks, min_size=body.min_size,
                         iters=body.iters, deployment=body.deployment)  # fmt: skip
    else:
        try:  # the names against the registry now, not hours later on a worker
            parse_source_mix(body.source or ctx.settings.prompt_source, body.num_images)
        except ShapeMinerError as e:
            raise HTTPException(422, f"source: {e}") from None
        req = RunRequest(name=body.name or default_run_name(body.prompt), prompt=body.prompt, source=body.source,
                         num_images=body.num_images, min_size=body.min_size, iters=body.iters,
                         deployment=body.deployment)  # fmt: skip
    cap = ctx.settings.api_max_runs
    with ctx.launch_lock:  # count and start as one step: two requests cannot both take the last place
        try:
            running = ctx.launcher.in_progress()
            if running >= cap:
                raise HTTPException(
                    429,
                    f"{running} runs started through the API are in progress, at most {cap} at once "
                    "(SHAPEMINER_API_MAX_RUNS); try again later",
                    headers={"Retry-After": str(RETRY_AFTER_S)},
                )
            res = ctx.launcher.launch(req)
        except RunConflict as e:
            raise HTTPException(409, str(e)) from None
        except InputError as e:
            raise HTTPException(422, f"{e.source}: {e.problem}") from None
        except LaunchError as e:
            raise HTTPException(503, str(e)) from None
    return {"name": res.name, "launcher": res.launcher, "status": res.status, "flow_run_id": res.flow_run_id,
            "flow_run_name": res.flow_run_name, "url": f"/api/runs/{res.name}"}  # fmt: skip


@router.get("/healthz", response_model=Health, tags=["ops"])
def healthz() -> dict[str, Any]:
    """The process answers."""
    return {"status": "ok"}


PROBE_KEY = "probe/00/" + "0" * 64


@router.get("/readyz", response_model=Ready, tags=["ops"], responses={503: {"model": Ready}})
def readyz(ctx: Ctx, response: Response) -> dict[str, Any]:
    """The catalogue database and the object store both answer (503 when either does not); and which of
    the configured prompt sources answer (probed at most every 5 minutes; they do not make it 503)."""
    db = store = "ok"
    try:
        with ctx.factory() as s:
            s.execute(text("SELECT 1"))
    except Exception:
        db = "unavailable"
    try:
        ctx.store.exists(PROBE_KEY)
    except Exception:
        store = "unavailable"
    ok = db == store == "ok"
    if not ok:
        response.status_code = 503
    sources: dict[str, dict[str, str]] = {}
    if ctx.sources is not None:
        try:
            for st in ctx.sources.get():
                sources[st.name] = {"status": "ok" if st.ok else "unavailable", "detail": scrub_text(st.detail)}
        except ShapeMinerError as e:  # an invalid SHAPEMINER_PROMPT_SOURCE
            sources["prompt_source"] = {"status": "unavailable", "detail": scrub_text(str(e))}
    return {"status": "ok" if ok else "unavailable", "database": db, "store": store, "sources": sources}


PROM = {"content": {"text/plain": {"schema": {"type": "string"}}}, "description": "Prometheus text format"}


@router.get("/metrics", tags=["ops"], response_class=Response, responses={200: PROM})
def metrics(ctx: Ctx) -> Response:
    """Prometheus metrics: runs by status, shapes, accepted shapes, request latencies by route."""
    return Response(ctx.metrics.render(), media_type="text/plain; version=0.0.4; charset=utf-8")
