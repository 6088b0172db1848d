"""The ``service`` benchmark suite: latency of the catalogue service under load on loopback.

1,000 shapes are filed into a fresh PostgreSQL database through :mod:`miner_core.catalogue.filing` (the
write protocol the mining flow uses): 10 runs over 5 prompts, 100 clusters each, each shape a small real
mesh (a scaled primitive: GLB + PLY), its turntable thumbnails, and 6 images (64 px PNG renders on a tinted
background) whose poses are the cameras that rendered them. The app then runs under uvicorn in its own
process on 127.0.0.1, and 2,000 requests -- half listings (random filters, sorts, pages of 50, a cursor
now and then), half shape details -- go out at concurrency 16 from an httpx async client, after 50
warm-up requests that are not counted. Latency is measured per request on the client (seconds from
sending to the last byte), and the CPU seconds the server process and the client spent per request are
recorded too: unlike latency, they do not grow when other work competes for the machine's CPUs. With
chromium present, screenshots of the gallery, a shape page and the ops page are written to
``benchmarks/screenshots/``.
"""

from __future__ import annotations

import asyncio
import contextlib
import hashlib
import io
import os
import shutil
import statistics
import tempfile
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import trimesh
from numpy.typing import NDArray

from miner_core.bench.common import peak_rss_mib
from miner_core.errors import ShapeMinerError

if TYPE_CHECKING:
    from multiprocessing.process import BaseProcess

    from sqlalchemy.orm import Session, sessionmaker

    from miner_core.catalogue.filing import ClusterRecord, ImageRecord, PoseRecord
    from miner_core.geometry.cameras import Camera
    from miner_core.store.base import Store

PG_ADMIN_URL = os.environ.get("SHAPEMINER_BENCH_PG_ADMIN", "postgresql+psycopg://postgres@127.0.0.1:5432/test")
PROMPTS = ["chair", "table", "lamp", "mug", "sofa"]
AZIMUTHS = (0.0, 60.0, 120.0, 180.0, 240.0, 300.0)


def _base_meshes() -> list[trimesh.Trimesh]:
    c = trimesh.creation
    return [c.box(extents=(1.0, 0.6, 0.4)), c.icosphere(subdivisions=2, radius=0.5), c.cylinder(radius=0.3, height=1.0),
            c.capsule(height=0.6, radius=0.25), c.cone(radius=0.45, height=1.0), c.torus(0.35, 0.12),
            c.box(extents=(0.3, 1.0, 0.3)), c.annulus(r_min=0.2, r_max=0.45, height=0.5)]  # fmt: skip


def _png(img: np.ndarray) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(img).save(buf, format="PNG")
    return buf.getvalue()


def _view_images(
    rng: np.random.Generator,
    store: Store,
    renders: list[NDArray[np.uint8]],
    cams: list[Camera],
    tint: NDArray[np.uint8],
    r: int,
    k: int,
) -> tuple[list[ImageRecord], list[PoseRecord], list[str]]:
    """One shape's images, put into ``store`` as PNG: each of ``renders`` (one per camera of ``cams``) with its
    black background painted ``tint`` and pixel (0, 0) set to (run ``r``, shape ``k`` mod 256, view) so that
    every image is distinct. Returns their image records, their poses (the rendering cameras, with a random
    loss) and their sha256 hex digests, in view order."""
    from miner_core.catalogue.filing import ImageRecord, PoseRecord

    images: list[ImageRecord] = []
    shas: list[str] = []
    poses: list[PoseRecord] = []
    for v, cam in enumerate(cams):
        img = renders[v].copy()
        bg = img.sum(axis=2) == 0
        img[bg] = tint
        img[0, 0] = [r, k % 256, v]  # every image distinct
        data = _png(img)
        sha = hashlib.sha256(data).hexdigest()
        key = store.put(data, "images", ".png")
        images.append(ImageRecord(source=f"https://images.example.org/{sha[:16]}.png", sha256=sha, width=64,
                                  height=64, store_key=key))  # fmt: skip
        loss = float(rng.uniform(0.05, 0.7))
        poses.append(PoseRecord(sha, cam.R.tolist(), cam.t.tolist(), cam.K.tolist(), loss, loss / 2))
        shas.append(sha)
    return images, poses, shas


def _bench_cluster(
    rng: np.random.Generator,
    store: Store,
    r: int,
    k: int,
    bases: list[trimesh.Trimesh],
    thumbs: list[list[bytes]],
    cams: list[Camera],
    renders: list[list[NDArray[np.uint8]]],
) -> tuple[list[ImageRecord], ClusterRecord]:
    """Cluster ``k`` of run ``r``: a random base mesh scaled by 0.8-1.2, its images (:func:`_view_images`, on a
    random tint) and a shape with a random reprojection loss (accepted when <= 0.4). Returns the images to
    file for the run and the cluster record."""
    from miner_core.catalogue.filing import ClusterRecord, ShapeRecord
    from miner_core.io.meshes import encode_mesh

    b = int(rng.integers(len(bases)))
    mesh = bases[b].copy()
    mesh.apply_scale(float(rng.uniform(0.8, 1.2)))
    tint = rng.integers(40, 200, 3).astype(np.uint8)
    images, poses, shas = _view_images(rng, store, renders[b], cams, tint, r, k)
    loss = float(rng.gamma(2.0, 0.12))
    shape = ShapeRecord(meshes={f: encode_mesh(mesh, f) for f in ("glb", "ply")}, reprojection_loss=loss,
                        one_minus_iou=min(1.0, loss * 0.8), accepted=loss <= 0.4, field_backend="grid",
                        thumbnails=thumbs[b], timings={"init": 1.0, "optimise": 10.0}, poses=poses)  # fmt: skip
    return images, ClusterRecord(k, 0.6, shas, shape)


def _end_run(factory: sessionmaker[Session], run_id: int, failed: bool, n_images: int, per_run: int) -> None:
    """Mark run ``run_id`` ended now, ``failed`` or succeeded, with its counts (images, clusters, shapes)."""
    from sqlalchemy import select

    from miner_core.catalogue.models import Run, utcnow

    with factory() as s, s.begin():
        row = s.scalars(select(Run).where(Run.id == run_id)).one()
        row.status, row.ended_at = ("failed" if failed else "succeeded"), utcnow()
        row.counts = {"images": n_images, "clusters": per_run, "shapes": per_run}


def fill_catalogue(database_url: str, store_url: str, n_shapes: int = 1000, runs: int = 10, views: int = 6,
                   seed: int = 0) -> dict[str, Any]:  # fmt: skip
    """File ``n_shapes`` shapes (see the module docstring); returns counts and seconds."""
    from miner_core.catalogue.db import open_catalogue
    from miner_core.catalogue.filing import ensure_run, file_cluster, file_images
    from miner_core.render.figures import showcase_camera, turntable_pngs
    from miner_core.render.shading import render_gray
    from miner_core.store.schemes import open_store

    t0 = time.perf_counter()
    rng = np.random.default_rng(seed)
    factory, store = open_catalogue(database_url), open_store(store_url)
    bases = _base_meshes()
    thumbs = [turntable_pngs(m, 128, 4) for m in bases]
    cams = [showcase_camera(64, az) for az in AZIMUTHS[:views]]
    renders = [[render_gray(np.asarray(m.vertices, np.float64), np.asarray(m.faces, np.int64), cam, background=0.0)
                for cam in cams] for m in bases]  # fmt: skip
    per_run = n_shapes // runs
    n_images = 0
    with factory() as s:
        from sqlalchemy import text

        s.execute(text("SELECT 1"))
    for r in range(runs):
        prompt = PROMPTS[r % len(PROMPTS)]
        run_id = ensure_run(factory, f"bench-{prompt}-{r:02d}", "prompt", prompt=prompt)
        images: list[ImageRecord] = []
        clusters: list[ClusterRecord] = []
        for k in range(per_run):
            shape_images, cluster = _bench_cluster(rng, store, r, k, bases, thumbs, cams, renders)
            images += shape_images
            clusters.append(cluster)
        file_images(factory, run_id, images)
        n_images += len(images)
        for cl in clusters:
            file_cluster(factory, store, run_id, cl)
        _end_run(factory, run_id, r == runs - 1, len(images), per_run)
    factory.kw["bind"].dispose()
    return {
        "shapes": per_run * runs,
        "images": n_images,
        "runs": runs,
        "fill_seconds": round(time.perf_counter() - t0, 1),
    }


WORKERS = 2  # one per core, as `shapeminer serve --workers 2` on this 2-core machine


def _serve(database_url: str, store_url: str, port: int) -> None:
    """The service in its own process tree (the load generator must not share its interpreter): ``WORKERS``
    uvicorn workers, each building the app from these settings in its environment."""
    from miner_core.service.server import serve

    os.environ.update({"SHAPEMINER_DATABASE_URL": database_url, "SHAPEMINER_STORE_URL": store_url,
                       "SHAPEMINER_RUN_LAUNCHER": "subprocess"})  # fmt: skip
    serve(None, "127.0.0.1", port, log_level="warning", workers=WORKERS)


def _request_plan(n: int, n_shapes: int, seed: int) -> list[tuple[str, str, dict[str, Any]]]:
    """(kind, path, params) of ``n`` requests: half listings, half details, shuffled."""
    rng = np.random.default_rng(seed)
    plan: list[tuple[str, str, dict[str, Any]]] = []
    for i in range(n):
        if i % 2 == 0:
            p: dict[str, Any] = {"limit": 50, "sort": str(rng.choice(["error", "-error", "date", "-date"]))}
            if rng.random() < 0.4:
                p["prompt"] = str(rng.choice(PROMPTS))
            if rng.random() < 0.3:
                p["accepted"] = "true"
            if rng.random() < 0.2:
                p["max_error"] = round(float(rng.uniform(0.1, 0.6)), 3)
            p["offset"] = int(rng.integers(0, 10)) * 50
            plan.append(("list", "/api/shapes", p))
        else:
            plan.append(("detail", f"/api/shapes/{int(rng.integers(1, n_shapes + 1))}", {}))
    order = rng.permutation(n)
    return [plan[k] for k in order]


async def _fire(base: str, plan: list[tuple[str, str, dict[str, Any]]], concurrency: int) -> list[dict[str, Any]]:
    import httpx

    sem = asyncio.Semaphore(concurrency)
    out: list[dict[str, Any]] = []
    limits = httpx.Limits(max_connections=concurrency, max_keepalive_connections=concurrency)
    async with httpx.AsyncClient(base_url=base, limits=limits, timeout=30.0) as client:

        async def one(kind: str, path: str, params: dict[str, Any]) -> None:
            async with sem:
                t0 = time.perf_counter()
                try:
                    r = await client.get(path, params=params)
                    ok = r.status_code == 200
                    if ok and kind == "list" and params.get("offset", 0) == 0 and "prompt" not in params:
                        body = r.json()
                        if body["next_cursor"] and len(out) % 7 == 0:  # follow a cursor now and then
                            r2 = await client.get(path, params={**params, "cursor": body["next_cursor"]})
                            ok = ok and r2.status_code == 200
                    status = str(r.status_code)
                except httpx.HTTPError as e:
                    ok, status = False, type(e).__name__
                out.append({"kind": kind, "seconds": time.perf_counter() - t0, "ok": ok, "status": status})

        await asyncio.gather(*(one(*x) for x in plan))
    return out


def _cpu_seconds(pid: int | None) -> float:
    """User + system CPU seconds so far of process ``pid`` and its live descendants (the uvicorn workers);
    -1 when it cannot be read."""
    import psutil

    try:
        root = psutil.Process(pid)
        procs = [root, *root.children(recursive=True)]
        return float(sum(p.cpu_times().user + p.cpu_times().system for p in procs))
    except (psutil.Error, ValueError):
        return -1.0


def _percentiles(xs: list[float]) -> dict[str, float]:
    if not xs:
        return {"p50_ms": float("nan"), "p95_ms": float("nan"), "p99_ms": float("nan")}
    q = np.percentile(np.asarray(xs) * 1000.0, [50, 95, 99])
    return {"p50_ms": round(float(q[0]), 2), "p95_ms": round(float(q[1]), 2), "p99_ms": round(float(q[2]), 2),
            "mean_ms": round(statistics.fmean(xs) * 1000.0, 2), "max_ms": round(max(xs) * 1000.0, 2)}  # fmt: skip


VIEWER_LOADED = "() => { const v = document.querySelector('model-viewer'); return !v || v.loaded; }"


def screenshots(base: str, out_dir: Path, shape_id: int) -> list[str]:
    """PNG screenshots of the gallery, one shape page and the ops page with Debian's chromium (headless);
    returns the files written (none when chromium or playwright is missing)."""
    chromium = shutil.which("chromium") or shutil.which("chromium-browser")
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        return []
    if chromium is None:
        return []
    out_dir.mkdir(parents=True, exist_ok=True)
    written = []
    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=chromium, args=["--headless", "--no-sandbox", "--disable-gpu"])
        page = b.new_page(viewport={"width": 1280, "height": 900})
        for name, url in (("gallery", "/"), ("shape", f"/shapes/{shape_id}"), ("ops", "/ops")):
            page.goto(base + url, wait_until="networkidle")
            if name == "shape":
                page.wait_for_function(VIEWER_LOADED, timeout=60_000)
                page.wait_for_timeout(1500)
            path = out_dir / f"{name}.png"
            page.screenshot(path=str(path), full_page=name != "gallery")
            written.append(str(path))
        b.close()
    return written


def _wait_ready(base: str, proc: BaseProcess) -> None:
    """Poll ``base + "/readyz"`` every 0.1 s until it answers 200; ShapeMinerError when the server process
    ``proc`` exits first or when 300 polls (about 30 s) go unanswered."""
    import httpx

    for _ in range(300):
        try:
            if httpx.get(base + "/readyz", timeout=1.0).status_code == 200:
                break
        except httpx.HTTPError:
            pass
        if not proc.is_alive():
            raise ShapeMinerError(f"bench service: the server process exited ({proc.exitcode})")
        time.sleep(0.1)
    else:
        raise ShapeMinerError("bench service: the server did not become ready in 30 s")


def _timed_load(
    base: str, plan: list[tuple[str, str, dict[str, Any]]], concurrency: int, server_pid: int | None
) -> tuple[list[dict[str, Any]], float, dict[str, float | None]]:
    """Fire ``plan`` at ``base`` (:func:`_fire`) and time it. Returns the per-request results, the wall-clock
    seconds of the whole load, and the CPU milliseconds per request spent by the server process tree
    ``server_pid`` (``server_cpu_ms_per_request``, None when unreadable) and by this client process
    (``client_cpu_ms_per_request``)."""
    import resource

    srv0, cli0 = _cpu_seconds(server_pid), resource.getrusage(resource.RUSAGE_SELF)
    t0 = time.perf_counter()
    results = asyncio.run(_fire(base, plan, concurrency))
    seconds = time.perf_counter() - t0
    srv1, cli1 = _cpu_seconds(server_pid), resource.getrusage(resource.RUSAGE_SELF)
    cpu = {
        "server_cpu_ms_per_request": round((srv1 - srv0) / len(plan) * 1000, 2) if srv0 >= 0 else None,
        "client_cpu_ms_per_request": round((cli1.ru_utime + cli1.ru_stime - cli0.ru_utime - cli0.ru_stime)
                                           / len(plan) * 1000, 2),
    }  # fmt: skip
    return results, seconds, cpu


def _service_report(
    results: list[dict[str, Any]],
    seconds: float,
    cpu: dict[str, float | None],
    filled: dict[str, Any],
    concurrency: int,
    load_before: list[float],
    shots: list[str],
    metrics_text: str,
) -> dict[str, Any]:
    """The suite's JSON from the timed requests (``results`` over ``seconds`` of wall clock, ``cpu`` from
    :func:`_timed_load`), the fill's counts (:func:`fill_catalogue`), the load average before the run, the
    screenshots written and the server's ``/metrics`` text: summary, latency percentiles (ms) overall and per
    kind, error samples, targets and the setup in words."""
    errors = [r for r in results if not r["ok"]]
    allp = _percentiles([r["seconds"] for r in results])
    kinds = {}
    for k in ("list", "detail"):
        xs = [r["seconds"] for r in results if r["kind"] == k]
        kinds[k] = {"requests": len(xs), **_percentiles(xs)}
    return {
        "summary": {
            "requests": len(results),
            "errors": len(errors),
            "concurrency": concurrency,
            **{k: v for k, v in allp.items() if k in ("p50_ms", "p95_ms", "p99_ms")},
            "requests_per_second": round(len(results) / seconds, 1),
            **cpu,
            "shapes": filled["shapes"],
            "images": filled["images"],
            "fill_seconds": filled["fill_seconds"],
            "peak_rss_mib": round(peak_rss_mib(), 1),
        },
        "latency": {"all": allp, **kinds},
        "error_samples": errors[:10],
        "targets": {"p95_ms": "<= 100", "errors": "0"},
        "load_average_before": load_before,  # 1, 5, 15 min: other work on the machine competes for its CPUs
        "screenshots": shots,
        "server_metrics_shapes": next(
            (ln for ln in metrics_text.splitlines() if ln.startswith("shapeminer_shapes ")), None
        ),
        "setup": (
            f"PostgreSQL 127.0.0.1:5432 (fresh database), file store; uvicorn ({WORKERS} worker processes) on "
            f"127.0.0.1 in a separate process tree; httpx.AsyncClient, keep-alive, concurrency {concurrency}; "
            "half listings "
            "(limit 50, random filters / sort / offset, cursors followed now and then), half shape details; "
            "50 warm-up requests not counted; latency measured on the client"
        ),
    }


def run_service_bench(n_shapes: int = 1000, requests: int = 2000, concurrency: int = 16, seed: int = 0,
                      screenshot_dir: Path | None = Path("benchmarks/screenshots")) -> dict[str, Any]:  # fmt: skip
    """See the module docstring; returns the suite's JSON (summary, per-kind latencies, targets)."""
    import multiprocessing as mp

    import httpx

    from miner_core.catalogue.db import scratch_database
    from miner_core.service.server import free_port

    load_before = [round(x, 2) for x in os.getloadavg()]
    proc = None
    with contextlib.ExitStack() as stack:
        db_url = stack.enter_context(scratch_database(PG_ADMIN_URL, "shapeminer_bench", migrate=True))

        def stop_server() -> None:  # runs before the database is dropped (callbacks unwind last-in first)
            if proc is not None:
                proc.terminate()
                proc.join(10)

        stack.callback(stop_server)
        with tempfile.TemporaryDirectory() as tmp:
            store_url = f"file://{tmp}/store"
            filled = fill_catalogue(db_url, store_url, n_shapes, seed=seed)
            port = free_port()
            # not a daemon: its uvicorn supervisor starts worker processes (terminated in the finally below)
            proc = mp.get_context("spawn").Process(target=_serve, args=(db_url, store_url, port))
            proc.start()
            base = f"http://127.0.0.1:{port}"
            _wait_ready(base, proc)
            asyncio.run(_fire(base, _request_plan(50, n_shapes, seed + 1), concurrency))  # warm-up, not counted
            plan = _request_plan(requests, n_shapes, seed)
            results, seconds, cpu = _timed_load(base, plan, concurrency, proc.pid)
            shots = screenshots(base, screenshot_dir, 1) if screenshot_dir is not None else []
            metrics_text = httpx.get(base + "/metrics", timeout=5.0).text
    return _service_report(results, seconds, cpu, filled, concurrency, load_before, shots, metrics_text)


def bench_service() -> dict[str, Any]:
    """See the module docstring."""
    return run_service_bench()
