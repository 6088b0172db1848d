"""Server-rendered pages (Jinja2, a little JavaScript): the shape gallery, a shape's page, the ops page.

* ``/`` -- a grid of shapes with their thumbnails, the listing's filters as a form, pages.
* ``/shapes/{id}`` -- the turntable frames (cycled by ``turntable.js``), an interactive 3D view of the
  GLB (``<model-viewer>``, vendored under ``static/vendor/`` by ``make vendor``; without it the page says
  so and shows everything else), the cluster's images with the reprojected silhouette drawn over each and
  their errors, and the reviews.
* ``/ops`` -- warnings, runs in progress with live stage progress (``ops.js`` polls ``/api/runs``), recent
  runs with duration, acceptance and failures, per-prompt trends over days, source yields, and the
  reprojection-error distribution (inline SVG).
* ``/runs/{name}`` -- one run: stage progress and timings, its flow run, per-cluster seconds and failures.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

from fastapi import APIRouter, Query, Request
from fastapi.responses import HTMLResponse
from fastapi.templating import Jinja2Templates

from miner_core.catalogue import monitoring, queries
from miner_core.service.api import IdPath, RunName, list_page, run_summary, run_view, shape_view
from miner_core.service.context import TEMPLATES_DIR, ServiceContext
from miner_core.service.redact import scrub_text
from miner_core.service.schemas import PROBLEM_JSON, TEXT_PATTERN

router = APIRouter()
templates = Jinja2Templates(directory=str(TEMPLATES_DIR))


def seconds_text(s: float | None) -> str:
    """Seconds as people read them: ``42 s``, ``3.5 min``, ``2.1 h`` (empty for None)."""
    if s is None:
        return ""
    if s < 90:
        return f"{s:.0f} s"
    return f"{s / 60:.1f} min" if s < 5400 else f"{s / 3600:.1f} h"


templates.env.filters["seconds"] = seconds_text
PAGE = 24
HTML = {"content": {"text/html": {"schema": {"type": "string"}}}, "description": "HTML page"}


def _ctx(request: Request) -> ServiceContext:
    ctx: ServiceContext = request.app.state.ctx
    return ctx


@router.get("/", response_class=HTMLResponse, tags=["pages"], responses={200: HTML, 422: PROBLEM_JSON[422]})
def gallery(
    request: Request,
    prompt: Annotated[str | None, Query(max_length=200, pattern=TEXT_PATTERN)] = None,
    run: Annotated[str | None, Query(max_length=200, pattern=TEXT_PATTERN)] = None,
    accepted: Annotated[bool | None, Query()] = None,
    max_error: Annotated[float | None, Query(ge=0, le=1e9, allow_inf_nan=False)] = None,
    sort: Annotated[Literal["error", "-error", "date", "-date"], Query()] = "error",
    page: Annotated[int, Query(ge=1, le=100_000)] = 1,
) -> HTMLResponse:
    """The gallery: a grid of shapes with thumbnails and filters."""
    prompt, run = prompt or None, run or None
    q = queries.ShapeQuery(prompt, run, accepted, max_error, sort, PAGE, (page - 1) * PAGE)
    data = list_page(_ctx(request), q)
    pages = max(1, -(-data["total"] // PAGE))
    filters = {"prompt": prompt or "", "run": run or "", "accepted": "" if accepted is None else str(accepted).lower(),
               "max_error": "" if max_error is None else f"{max_error:g}", "sort": sort}  # fmt: skip
    return templates.TemplateResponse(
        request, "gallery.html", {"data": data, "page": page, "pages": pages, "filters": filters, "title": "Shapes"}
    )


@router.get("/shapes/{shape_id}", response_class=HTMLResponse, tags=["pages"],
            responses={200: HTML, 404: PROBLEM_JSON[404], 422: PROBLEM_JSON[422]})  # fmt: skip
def shape_page(request: Request, shape_id: IdPath) -> HTMLResponse:
    """One shape: turntable, 3D view, the cluster's images with reprojected silhouettes and errors."""
    ctx = _ctx(request)
    d = shape_view(ctx, shape_id)
    return templates.TemplateResponse(
        request, "shape.html", {"s": d, "viewer": ctx.viewer_available, "title": f"Shape {shape_id}"}
    )


def _svg_bars(bins: list[dict[str, Any]], width: int = 560, height: int = 180) -> dict[str, Any]:
    """Bar geometry (pixels) of a histogram for the ops page's inline SVG."""
    peak = max([b["count"] for b in bins] + [1])
    bw = width / max(len(bins), 1)
    bars = []
    for k, b in enumerate(bins):
        h = (height - 30) * b["count"] / peak
        label = f"≥{b['lo']:g}" if b["hi"] is None else f"{b['lo']:g}–{b['hi']:g}"
        bars.append({"x": k * bw + 2, "y": height - 20 - h, "w": bw - 4, "h": h, "count": b["count"], "label": label,
                     "cx": k * bw + bw / 2})  # fmt: skip
    return {"width": width, "height": height, "bars": bars}


@router.get("/ops", response_class=HTMLResponse, tags=["pages"], responses={200: HTML})
def ops_page(request: Request) -> HTMLResponse:
    """Operators' view: warnings (a scheduled prompt that did not run, an acceptance drop, a run queued an
    hour with no worker taking it), the runs in progress with their stage progress (refreshed in place by
    ``ops.js`` from ``/api/runs``), recent runs with duration, acceptance and failures, per-prompt trends over
    days, source yields, the error distribution."""
    ctx = _ctx(request)
    ctx.sweep()
    rows = queries.list_runs(ctx.factory, limit=50)  # one query serves the run table and the source yields
    runs = [run_summary(ctx, r) for r in rows]
    active = [run_summary(ctx, r) for st in ("running", "queued") for r in queries.list_runs(ctx.factory, 50, 0, st)]
    stats = queries.catalogue_stats(ctx.factory)
    total = [dict(b) for b in stats[0]["error_histogram"]] if stats else queries.histogram([])
    for st in stats[1:]:
        for t, b in zip(total, st["error_histogram"], strict=True):
            t["count"] += b["count"]
    by_status: dict[str, int] = {}
    for r in runs:
        by_status[r["status"]] = by_status.get(r["status"], 0) + 1
    yields = queries.source_yields(rows)
    for y in yields:
        y["last_error"] = scrub_text(y["last_error"]) if y["last_error"] else None
    health = monitoring.prompt_health(ctx.factory, ctx.settings.scheduled_prompt_list())
    page = {"runs": runs, "active": active, "stats": stats, "chart": _svg_bars(total), "by_status": by_status,
            "yields": yields, "warnings": monitoring.warnings(health) + monitoring.queued_warnings(ctx.factory),
            "health": health, "trends": monitoring.prompt_trends(ctx.factory), "title": "Operations"}  # fmt: skip
    return templates.TemplateResponse(request, "ops.html", page)


@router.get("/runs/{name}", response_class=HTMLResponse, tags=["pages"],
            responses={200: HTML, 404: PROBLEM_JSON[404], 422: PROBLEM_JSON[422]})  # fmt: skip
def run_page(request: Request, name: RunName) -> HTMLResponse:
    """One run: status, each stage's progress, seconds and rate (refreshed in place while it runs), the
    Prefect flow run, per-cluster reconstruction seconds and device, failed clusters with their reasons,
    images not used per reason."""
    d = run_view(_ctx(request), name, limit=50)
    return templates.TemplateResponse(request, "run.html", {"r": d, "title": f"Run {name}"})
