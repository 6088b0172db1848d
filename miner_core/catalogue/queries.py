"""What people ask of the catalogue: shapes by prompt, run, acceptance and error; one shape; the runs.

The CLI uses :func:`list_shapes`, :func:`shape_detail` and :func:`list_runs`; the service adds paging
with a total and a keyset cursor (:func:`page_shapes`), clusters, run details, per-prompt statistics,
reviews and the mesh bytes of a shape in any export format (:func:`shape_mesh_bytes`, the same bytes as
``shapeminer shapes export``).
"""

from __future__ import annotations

import base64
import binascii
import itertools
import json
import math
import re
import sys
from collections import Counter
from dataclasses import asdict, dataclass, field
from datetime import UTC, datetime
from typing import Any, Literal

from sqlalchemy import Select, and_, case, func, literal_column, or_, select
from sqlalchemy.orm import Session, sessionmaker

from miner_core.catalogue.lifecycle import STAGES, aware
from miner_core.catalogue.models import Cluster, Image, Pose, Review, Run, Shape, utcnow
from miner_core.errors import InputError


@dataclass(frozen=True)
class ShapeRow:
    """One line of ``shapes list``."""

    id: int
    run: str
    prompt: str | None
    cluster: int
    images: int
    reprojection_loss: float
    one_minus_iou: float
    accepted: bool
    field_backend: str
    formats: list[str]

    def to_json(self) -> dict[str, Any]:
        return asdict(self)


def list_shapes(
    factory: sessionmaker[Session],
    prompt: str | None = None,
    run: str | None = None,
    accepted: bool = False,
    max_error: float | None = None,
    limit: int = 1000,
) -> list[ShapeRow]:
    """Shapes matching every filter given, best (lowest converged reprojection loss) first. ``prompt``
    matches case-insensitively as a substring."""
    q = select(Shape, Cluster, Run).join(Cluster, Shape.cluster_id == Cluster.id).join(Run, Cluster.run_id == Run.id)
    if prompt is not None:
        q = q.where(func.lower(Run.prompt).contains(prompt.lower()))
    if run is not None:
        q = q.where(Run.name == run)
    if accepted:
        q = q.where(Shape.accepted.is_(True))
    if max_error is not None:
        q = q.where(Shape.reprojection_loss <= max_error)
    q = q.order_by(Shape.reprojection_loss, Shape.id).limit(limit)
    with factory() as s:
        return [
            ShapeRow(
                sh.id,
                r.name,
                r.prompt,
                cl.label,
                cl.size,
                sh.reprojection_loss,
                sh.one_minus_iou,
                sh.accepted,
                sh.field_backend,
                sorted(sh.mesh_keys),
            )
            for sh, cl, r in s.execute(q).all()
        ]


def shape_detail(factory: sessionmaker[Session], shape_id: int) -> dict[str, Any]:
    """Everything about one shape: its row, run, cluster, object keys, every pose with its image, the images of
    its cluster the reconstruction left out with why, and its reviews, newest first (three queries in one
    session, a fourth when some image was left out)."""
    # Core column selects, not ORM entities: the service's hottest read, and the rows are only read
    with factory() as s:
        row = s.execute(
            select(Shape.id, Shape.reprojection_loss, Shape.one_minus_iou, Shape.accepted, Shape.views_disagreeing,
                   Shape.mirror_asymmetry, Shape.rejected_reason, Shape.field_backend, Shape.mesh_keys,
                   Shape.thumbnail_keys, Shape.timings, Shape.metrics, Shape.created_at, Shape.left_out,
                   Cluster.id, Cluster.label, Cluster.threshold, Cluster.size, Run.name, Run.prompt)
            .join(Cluster, Shape.cluster_id == Cluster.id)
            .join(Run, Cluster.run_id == Run.id)
            .where(Shape.id == shape_id)
        ).first()  # fmt: skip
        if row is None:
            raise InputError(f"shape {shape_id}", "no such shape in the catalogue")
        (sid, loss, miou, accepted, disagreeing, asymmetry, reason, backend, mesh_keys, thumbs, timings, metrics,
         created, left_out, cl_id, cl_label, cl_threshold, cl_size, run_name, run_prompt) = row  # fmt: skip
        poses = s.execute(
            select(Pose.R, Pose.t, Pose.K, Pose.reprojection_loss, Pose.one_minus_iou, Image.source, Image.id,
                   Image.store_key, Image.width, Image.height, Image.sha256, Image.caption, Image.licence,
                   Image.attribution)
            .join(Image, Pose.image_id == Image.id)
            .where(Pose.shape_id == shape_id)
            .order_by(Image.id)
        ).all()  # fmt: skip
        left = s.execute(
            select(Image.id, Image.source, Image.store_key, Image.sha256)
            .where(Image.cluster_id == cl_id, Image.sha256.in_(list(left_out)))
            .order_by(Image.id)
        ).all() if left_out else []  # fmt: skip
        reviews = s.execute(
            select(Review.id, Review.shape_id, Review.decision, Review.note, Review.created_at)
            .where(Review.shape_id == shape_id)
            .order_by(Review.id.desc())
        ).all()
        return {
            "id": sid,
            "run": run_name,
            "prompt": run_prompt,
            "cluster": {"id": cl_id, "label": cl_label, "threshold": cl_threshold, "size": cl_size},
            "reprojection_loss": loss,
            "one_minus_iou": miou,
            "accepted": accepted,
            "views_disagreeing": disagreeing,
            "mirror_asymmetry": asymmetry,
            "rejected_reason": reason,
            "field_backend": backend,
            "mesh_keys": mesh_keys,
            "thumbnail_keys": thumbs,
            "timings": timings,
            "metrics": metrics,
            "created_at": created.isoformat() if created else None,
            "poses": [
                {"image": src, "image_id": iid, "image_key": key, "width": w, "height": h, "sha256": sha, "R": R,
                 "t": t, "K": K, "reprojection_loss": loss, "one_minus_iou": miou, "caption": cap, "licence": lic,
                 "attribution": attr}
                for R, t, K, loss, miou, src, iid, key, w, h, sha, cap, lic, attr in poses
            ],
            "left_out": [{"image": src, "image_id": iid, "image_key": key, "sha256": sha, "reason": left_out[sha]}
                         for iid, src, key, sha in left],
            "reviews": [review_json(r) for r in reviews],
        }  # fmt: skip


def run_header(run: Run, now: datetime | None = None) -> dict[str, Any]:
    """The fields every view of a run starts with: name, source kind, prompt, status, start and end, and its
    lifecycle (:mod:`~miner_core.catalogue.lifecycle`): the stage in progress, each stage's progress and
    seconds, the last heartbeat, ``duration_s`` (start to end, or to ``now`` while queued or running), the
    attempts and the Prefect flow run."""
    started, ended = aware(run.started_at), aware(run.ended_at)
    until = ended or (now or utcnow())
    return {
        "name": run.name,
        "source_kind": run.source_kind,
        "prompt": run.prompt,
        "status": run.status,
        "started_at": utc_iso(started),
        "ended_at": utc_iso(ended),
        "duration_s": max(0.0, (until - started).total_seconds()) if started else None,
        "stage": run.stage,
        "stages": stage_view(run.stages or {}),
        "heartbeat_at": utc_iso(aware(run.heartbeat_at)),
        "attempts": int(run.attempts or 0),
        "flow_run_id": run.flow_run_id,
    }


def stage_view(stages: dict[str, Any]) -> list[dict[str, Any]]:
    """``runs.stages`` as a list in pipeline order, each with ``rate`` (items done per second when the stage
    ended and took time, else None) and ``note`` (the group stage's ``no_clusters``: why it found no cluster,
    else None); per-cluster timings left out (the run detail shows them)."""
    out = []
    for name in STAGES:
        e = stages.get(name)
        if not isinstance(e, dict):
            continue
        sec = e.get("seconds")
        rate = e.get("done", 0) / sec if isinstance(sec, int | float) and sec > 0 and e.get("done") else None
        out.append({"stage": name, "done": e.get("done"), "total": e.get("total"), "unit": e.get("unit"),
                    "started_at": e.get("started_at"), "ended_at": e.get("ended_at"), "seconds": sec,
                    "rate": rate, "note": e.get("no_clusters")})  # fmt: skip
    return out


def list_runs(
    factory: sessionmaker[Session], limit: int | None = None, offset: int = 0, status: str | None = None
) -> list[dict[str, Any]]:
    """The runs, newest first, with their image, cluster, shape and accepted-shape counts from the rows
    themselves: every run (of ``status`` when given), or (``limit``) at most ``limit`` of them after skipping
    ``offset``; the counts are computed for the runs returned only."""
    with factory() as s:
        stmt = select(Run).order_by(Run.started_at.desc(), Run.id.desc())
        if status is not None:
            stmt = stmt.where(Run.status == status)
        if limit is not None:
            stmt = stmt.limit(limit).offset(offset)
        elif offset:
            stmt = stmt.offset(offset)
        runs = list(s.scalars(stmt))
        ids = [r.id for r in runs]
        if not ids:
            return []
        n_img = dict(
            s.execute(select(Image.run_id, func.count()).where(Image.run_id.in_(ids)).group_by(Image.run_id))
            .tuples()
            .all()
        )
        n_cl = dict(
            s.execute(select(Cluster.run_id, func.count()).where(Cluster.run_id.in_(ids)).group_by(Cluster.run_id))
            .tuples()
            .all()
        )
        n_sh = shape_counts(s, ids)
        now = utcnow()
        return [
            {
                **run_header(r, now),
                "source": r.source,
                "images": int(n_img.get(r.id, 0)),
                "clusters": int(n_cl.get(r.id, 0)),
                "shapes": n_sh.get(r.id, (0, 0))[0],
                "accepted": n_sh.get(r.id, (0, 0))[1],
                "failed_clusters": len((r.counts or {}).get("reconstruction_failures") or {}),
                "fallbacks": r.fallbacks,
                "acquisition": (r.counts or {}).get("acquisition", {}),
                "failure": (r.counts or {}).get("failure"),
            }
            for r in runs
        ]


def shape_counts(s: Session, run_ids: list[int] | None = None) -> dict[int, tuple[int, int]]:
    """Run id -> (shapes, accepted shapes), for ``run_ids`` or every run (one SQL group by run)."""
    stmt = (
        select(Cluster.run_id, func.count(), func.sum(case((Shape.accepted.is_(True), 1), else_=0)))
        .join(Shape, Shape.cluster_id == Cluster.id)
        .group_by(Cluster.run_id)
    )
    if run_ids is not None:
        stmt = stmt.where(Cluster.run_id.in_(run_ids))
    return {int(rid): (int(n), int(acc or 0)) for rid, n, acc in s.execute(stmt)}


def source_yields(runs: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The acquisition yield of each prompt source over ``runs`` (:func:`list_runs` rows): runs that used it,
    images asked and named, the downloader's statuses, ``yield`` (ok / named), and its latest error."""
    out: dict[str, dict[str, Any]] = {}
    for r in runs:  # newest first: the first error seen is the latest
        for name, y in (r.get("acquisition") or {}).items():
            e = out.setdefault(name, {"source": name, "runs": 0, "asked": 0, "named": 0, "ok": 0, "duplicate": 0,
                                      "skipped": 0, "failed": 0, "errors": 0, "last_error": None})  # fmt: skip
            e["runs"] += 1
            for k in ("asked", "named", "ok", "duplicate", "skipped", "failed"):
                v = y.get(k, 0)
                e[k] += int(v) if isinstance(v, int | float) else 0
            if y.get("error"):
                e["errors"] += 1
                e["last_error"] = e["last_error"] or str(y["error"])
    for e in out.values():
        e["yield"] = e["ok"] / e["named"] if e["named"] else None
    return sorted(out.values(), key=lambda e: e["source"])


def count_runs(factory: sessionmaker[Session], status: str | None = None) -> int:
    """How many runs the catalogue holds (of ``status`` when given)."""
    stmt = select(func.count()).select_from(Run)
    if status is not None:
        stmt = stmt.where(Run.status == status)
    with factory() as s:
        return int(s.scalar(stmt) or 0)


SortKey = Literal["error", "-error", "date", "-date"]
SORT_KEYS: tuple[str, ...] = ("error", "-error", "date", "-date")
# reprojection-loss histogram edges (converged BCE); the last bin holds everything from 1.0 up
ERROR_BIN_EDGES: tuple[float, ...] = (0.0, 0.05, 0.1, 0.15, 0.2, 0.3, 0.4, 0.6, 0.8, 1.0, math.inf)


@dataclass(frozen=True)
class ShapeQuery:
    """Filters, order and page of :func:`page_shapes`. ``prompt`` matches case-insensitively as a literal
    substring (``%`` and ``_`` are not wildcards); ``accepted`` None means either; ``max_error`` bounds the
    converged reprojection loss. ``cursor`` (from a previous page) continues after its last row and wins
    over ``offset``."""

    prompt: str | None = None
    run: str | None = None
    accepted: bool | None = None
    max_error: float | None = None
    sort: SortKey = "error"
    limit: int = 50
    offset: int = 0
    cursor: str | None = None


@dataclass(frozen=True)
class ShapePage:
    """One page of shapes: the rows, how many match in all, and the cursor of the next page (None at the end)."""

    items: list[ShapeRow]
    total: int
    next_cursor: str | None
    created: list[str] = field(default_factory=list)  # ISO times of the rows, aligned with items


def _sort_column(sort: str) -> Any:
    return Shape.reprojection_loss if sort.lstrip("-") == "error" else Shape.created_at


def utc_iso(dt: datetime | None) -> str | None:
    """ISO 8601 in UTC with the offset; SQLite hands back naive datetimes, which were written as UTC."""
    if dt is None:
        return None
    return (dt if dt.tzinfo is not None else dt.replace(tzinfo=UTC)).isoformat()


def encode_cursor(sort: str, value: float | datetime, shape_id: int) -> str:
    """An opaque cursor: the sort key and id of the last row of a page (URL-safe base64 of JSON)."""
    v: Any = utc_iso(value) if isinstance(value, datetime) else float(value)
    raw = json.dumps({"s": sort, "v": v, "i": int(shape_id)}, separators=(",", ":")).encode()
    return base64.urlsafe_b64encode(raw).decode().rstrip("=")


def decode_cursor(cursor: str, sort: str) -> tuple[float | datetime, int]:
    """The (sort key, id) of ``cursor``; InputError when it is malformed or was made for another order."""
    try:
        raw = base64.urlsafe_b64decode(cursor + "=" * (-len(cursor) % 4))
        d = json.loads(raw)
        if not isinstance(d, dict) or d.get("s") != sort or not isinstance(d.get("i"), int):
            raise ValueError
        shape_id = int(d["i"])
        if not 0 <= shape_id < 2**31:
            raise ValueError
        if sort.lstrip("-") == "error":
            num = float(d["v"])
            if not math.isfinite(num):
                raise ValueError
            value: float | datetime = num
        else:
            value = datetime.fromisoformat(str(d["v"]))
            if value.tzinfo is None:
                raise ValueError
    except (ValueError, TypeError, KeyError, binascii.Error, UnicodeDecodeError, OverflowError):
        raise InputError("cursor", f"not a cursor of a {sort!r} listing") from None
    return value, shape_id


def _filtered(q: ShapeQuery, stmt: Select[Any]) -> Select[Any]:
    if q.prompt is not None:
        stmt = stmt.where(func.lower(Run.prompt).contains(q.prompt.lower(), autoescape=True))
    if q.run is not None:
        stmt = stmt.where(Run.name == q.run)
    if q.accepted is not None:
        stmt = stmt.where(Shape.accepted.is_(q.accepted))
    if q.max_error is not None:
        stmt = stmt.where(Shape.reprojection_loss <= q.max_error)
    return stmt


def page_shapes(factory: sessionmaker[Session], q: ShapeQuery) -> ShapePage:
    """One page of the shapes matching ``q``, in the order ``q.sort`` (``error``: lowest converged
    reprojection loss first; ``date``: oldest filed first; ``-`` reverses), ties broken by id. Paging by
    cursor is stable under concurrent inserts; paging by offset is the plain SQL offset. One query: the
    total rides along as a window count (a second, plain count runs only for a page past the end)."""
    if q.sort not in SORT_KEYS:
        raise InputError("sort", f"must be one of {', '.join(SORT_KEYS)}, got {q.sort!r}")
    col = _sort_column(q.sort)
    desc = q.sort.startswith("-")
    joined = select(func.count(Shape.id)).select_from(Shape).join(Cluster, Shape.cluster_id == Cluster.id)
    count_stmt = _filtered(q, joined.join(Run, Cluster.run_id == Run.id))
    cols = (Shape.id, Run.name, Run.prompt, Cluster.label, Cluster.size, Shape.reprojection_loss, Shape.one_minus_iou,
            Shape.accepted, Shape.field_backend, Shape.mesh_keys, Shape.created_at)  # fmt: skip
    base = select(*cols).join(Cluster, Shape.cluster_id == Cluster.id).join(Run, Cluster.run_id == Run.id)
    stmt = _filtered(q, base)
    # the total over the filters alone, before the cursor narrows the rows
    stmt = stmt.add_columns(func.count().over().label("total")) if q.cursor is None else stmt
    if q.cursor is not None:
        value, last_id = decode_cursor(q.cursor, q.sort)
        if desc:
            stmt = stmt.where(or_(col < value, and_(col == value, Shape.id < last_id)))
        else:
            stmt = stmt.where(or_(col > value, and_(col == value, Shape.id > last_id)))
    order = (col.desc(), Shape.id.desc()) if desc else (col.asc(), Shape.id.asc())
    stmt = stmt.order_by(*order).limit(q.limit + 1)
    if q.cursor is None and q.offset:
        stmt = stmt.offset(q.offset)
    with factory() as s:
        rows = s.execute(stmt).all()
        if q.cursor is None and rows:
            total = int(rows[0][-1])
        else:
            total = int(s.scalar(count_stmt) or 0)
    more = len(rows) > q.limit
    rows = rows[: q.limit]
    items = [ShapeRow(r[0], r[1], r[2], r[3], r[4], r[5], r[6], r[7], r[8], sorted(r[9] or {})) for r in rows]
    nxt = None
    if more and rows:
        last = rows[-1]
        nxt = encode_cursor(q.sort, last[5] if q.sort.lstrip("-") == "error" else last[10], last[0])
    created = [utc_iso(r[10]) or "" for r in rows]
    return ShapePage(items, total, nxt, created)


def shape_mesh_bytes(factory: sessionmaker[Session], store: Any, shape_id: int, fmt: str) -> bytes:
    """The shape's mesh as ``fmt`` (glb | ply | obj): the stored object, or converted from a stored format
    (the first in sorted order) exactly as ``shapeminer shapes export`` does."""
    from miner_core.io.meshes import EXPORT_FORMATS, decode_mesh, encode_mesh

    if fmt not in EXPORT_FORMATS:
        raise InputError("format", f"must be one of {', '.join(EXPORT_FORMATS)}, got {fmt!r}")
    with factory() as s:
        sh = s.get(Shape, shape_id)
        if sh is None:
            raise InputError(f"shape {shape_id}", "no such shape in the catalogue")
        keys: dict[str, str] = dict(sh.mesh_keys)
    if not keys:
        raise InputError(f"shape {shape_id}", "no mesh stored")
    if fmt in keys:
        return bytes(store.get(keys[fmt]))
    src = sorted(keys)[0]
    return encode_mesh(decode_mesh(store.get(keys[src]), src, keys[src]), fmt)


def cluster_detail(factory: sessionmaker[Session], cluster_id: int) -> dict[str, Any]:
    """One cluster: its run, label, threshold, size, member images (id, source, status) and shape id."""
    with factory() as s:
        cl = s.get(Cluster, cluster_id)
        if cl is None:
            raise InputError(f"cluster {cluster_id}", "no such cluster in the catalogue")
        ims = s.scalars(select(Image).where(Image.cluster_id == cl.id).order_by(Image.id)).all()
        return {
            "id": cl.id,
            "run": cl.run.name,
            "prompt": cl.run.prompt,
            "label": cl.label,
            "threshold": cl.threshold,
            "size": cl.size,
            "shape_id": cl.shape.id if cl.shape is not None else None,
            "images": [{"id": im.id, "source": im.source, "status": im.status, "sha256": im.sha256,
                        "caption": im.caption, "licence": im.licence, "attribution": im.attribution} for im in ims],
        }


def run_detail(
    factory: sessionmaker[Session], name: str, skipped_limit: int | None = None, skipped_offset: int = 0
) -> dict[str, Any]:
    """One run: status, recorded and row counts, timings (wall seconds and the per-stage seconds of its
    shapes' reconstructions, summed), fallbacks, failed clusters, and its images not ``ok``: how many
    (``skipped_total``), how many per recorded reason (``skip_reasons``, one SQL group per reason), and the
    images themselves in id order -- all of them, or at most ``skipped_limit`` after ``skipped_offset``."""
    with factory() as s:
        run = s.scalar(select(Run).where(Run.name == name))
        if run is None:
            raise InputError(f"run {name}", "no such run in the catalogue")
        status_counts = dict(
            s.execute(select(Image.status, func.count()).where(Image.run_id == run.id).group_by(Image.status))
            .tuples()
            .all()
        )
        not_ok = (Image.run_id == run.id, Image.status != "ok")
        skipped_stmt = select(Image.source, Image.status, Image.reason).where(*not_ok).order_by(Image.id)
        if skipped_limit is not None:
            skipped_stmt = skipped_stmt.limit(skipped_limit).offset(skipped_offset)
        elif skipped_offset:
            skipped_stmt = skipped_stmt.offset(skipped_offset)
        skipped = s.execute(skipped_stmt).all()
        reasons = s.execute(select(Image.reason, func.count()).where(*not_ok).group_by(Image.reason)).tuples().all()
        n_cl = s.scalar(select(func.count()).select_from(Cluster).where(Cluster.run_id == run.id)) or 0
        shapes = s.execute(
            select(Shape.accepted, Shape.timings)
            .join(Cluster, Shape.cluster_id == Cluster.id)
            .where(Cluster.run_id == run.id)
        ).all()
        stage: dict[str, float] = {}
        for _, timings in shapes:
            for k, v in (timings or {}).items():
                if isinstance(v, int | float) and not isinstance(v, bool):
                    stage[k] = stage.get(k, 0.0) + float(v)
        wall = (run.ended_at - run.started_at).total_seconds() if run.ended_at and run.started_at else None
        failures = {str(k): v for k, v in ((run.counts or {}).get("reconstruction_failures") or {}).items()}
        skip_reasons: Counter[str] = Counter()
        for reason, n in reasons:
            skip_reasons[reason or "unknown"] += int(n)
        n_images = sum(int(v) for v in status_counts.values())
        return {
            **run_header(run),
            "counts": {
                "images": n_images,
                "images_ok": int(status_counts.get("ok", 0)),
                "images_skipped": int(status_counts.get("skipped", 0)),
                "images_failed": int(status_counts.get("failed", 0)),
                "clusters": int(n_cl),
                "shapes": len(shapes),
                "accepted": sum(1 for a, _ in shapes if a),
            },
            "recorded_counts": run.counts,
            "timings": {"wall_s": wall, "reconstruction_s": stage},
            "fallbacks": run.fallbacks,
            "skipped": [{"source": src, "status": st, "reason": reason} for src, st, reason in skipped],
            "skipped_total": n_images - int(status_counts.get("ok", 0)),
            "skip_reasons": dict(skip_reasons),
            "failed_clusters": failures,
            "cluster_timings": cluster_rows(run.stages or {}, failures),
            "failure_kinds": dict(Counter(reason_kind(str(v)) for v in failures.values())),
            "acquisition": (run.counts or {}).get("acquisition", {}),
            "failure": (run.counts or {}).get("failure"),
        }


def cluster_rows(stages: dict[str, Any], failures: dict[str, Any]) -> list[dict[str, Any]]:
    """Per reconstructed cluster, in id order: its seconds, the device it ran on, and why it failed (None when
    it gave a shape), from the reconstruct stage of ``runs.stages`` and the recorded failures."""
    rec = stages.get("reconstruct") if isinstance(stages.get("reconstruct"), dict) else {}
    found = (rec or {}).get("clusters")
    clusters = dict(found) if isinstance(found, dict) else {}
    ids = sorted(set(clusters) | set(failures), key=lambda k: (len(k), k))
    return [{"cluster": int(k) if k.isdigit() else k, "seconds": (clusters.get(k) or {}).get("seconds"),
             "device": (clusters.get(k) or {}).get("device"), "error": failures.get(k)} for k in ids]  # fmt: skip


_NUMBER = re.compile(r"\d+(\.\d+)?")


def reason_kind(reason: str) -> str:
    """The kind of a failure reason, for counting: the reason with every number replaced by ``N`` (``"3 views
    keep 4 keypoints"`` and ``"2 views keep 1 keypoints"`` are one kind), at most 80 characters."""
    return _NUMBER.sub("N", reason.strip())[:80] or "unknown"


def histogram(values: list[float], edges: tuple[float, ...] = ERROR_BIN_EDGES) -> list[dict[str, Any]]:
    """Counts of ``values`` in ``[edges[k], edges[k + 1])`` (the last bin is open above)."""
    out = []
    for lo, hi in itertools.pairwise(edges):
        n = sum(1 for v in values if lo <= v < hi)
        out.append({"lo": lo, "hi": None if math.isinf(hi) else hi, "count": n})
    return out


# the largest finite double: the open last bin holds finite values only, as :func:`histogram` counts them
_MAX_FINITE = sys.float_info.max


def _bin_expr(edges: tuple[float, ...] = ERROR_BIN_EDGES) -> Any:
    """SQL ``CASE`` giving the histogram bin (0-based) of a shape's reprojection loss, NULL for a value no bin
    holds (negative, infinite, NaN): the same bins as :func:`histogram`."""
    whens: list[tuple[Any, Any]] = []
    for k, (lo, hi) in enumerate(itertools.pairwise(edges)):
        upper = Shape.reprojection_loss <= _MAX_FINITE if math.isinf(hi) else Shape.reprojection_loss < hi
        whens.append((and_(Shape.reprojection_loss >= lo, upper), literal_column(str(k))))
    return case(*whens, else_=None)


def catalogue_stats(factory: sessionmaker[Session]) -> list[dict[str, Any]]:
    """Per prompt (None for folder and URL-list runs): runs, images, clusters, shapes, accepted and the
    histogram of the shapes' converged reprojection loss (:data:`ERROR_BIN_EDGES`), every figure a SQL
    aggregate grouped by prompt (the histogram by the bin of each loss, :func:`_bin_expr`): a handful of
    rows per prompt, whatever the number of shapes."""
    runs_of_prompt = select(Run.prompt, func.count()).group_by(Run.prompt)
    imgs = select(Run.prompt, func.count()).select_from(Image).join(Run, Image.run_id == Run.id).group_by(Run.prompt)
    cls = select(Run.prompt, func.count()).select_from(Cluster).join(Run, Cluster.run_id == Run.id)
    shape_rows = select(Shape).join(Cluster, Shape.cluster_id == Cluster.id).join(Run, Cluster.run_id == Run.id)
    shapes = shape_rows.with_only_columns(
        Run.prompt, func.count(), func.coalesce(func.sum(case((Shape.accepted.is_(True), 1), else_=0)), 0)
    ).group_by(Run.prompt)
    # grouped over a subquery: PostgreSQL would not see the CASE of SELECT and GROUP BY as one expression
    # (their bound edges are separate parameters)
    binned = shape_rows.with_only_columns(Run.prompt.label("prompt"), _bin_expr().label("bin")).subquery()
    bins = select(binned.c.prompt, binned.c.bin, func.count()).where(binned.c.bin.is_not(None))
    bins = bins.group_by(binned.c.prompt, binned.c.bin)
    with factory() as s:
        n_runs = dict(s.execute(runs_of_prompt).tuples().all())
        n_img = dict(s.execute(imgs).tuples().all())
        n_cl = dict(s.execute(cls.group_by(Run.prompt)).tuples().all())
        n_sh = {p: (int(n), int(a)) for p, n, a in s.execute(shapes).tuples().all()}
        n_bin = {(p, int(b)): int(n) for p, b, n in s.execute(bins).tuples().all()}
    out = []
    for prompt in sorted(n_runs, key=lambda p: (p is not None, p or "")):
        n, acc = n_sh.get(prompt, (0, 0))
        hist = histogram([])
        for k, b in enumerate(hist):
            b["count"] = n_bin.get((prompt, k), 0)
        out.append({"prompt": prompt, "runs": int(n_runs[prompt]), "images": int(n_img.get(prompt, 0)),
                    "clusters": int(n_cl.get(prompt, 0)), "accepted": acc, "shapes": n,
                    "error_histogram": hist})  # fmt: skip
    return out


def add_review(factory: sessionmaker[Session], shape_id: int, decision: str, note: str) -> dict[str, Any]:
    """Record a review (``accept`` | ``reject``, a note) of a shape at the current UTC time."""
    if decision not in ("accept", "reject"):
        raise InputError("decision", f"must be accept or reject, got {decision!r}")
    with factory() as s, s.begin():
        if s.get(Shape, shape_id) is None:
            raise InputError(f"shape {shape_id}", "no such shape in the catalogue")
        rv = Review(shape_id=shape_id, decision=decision, note=note, created_at=utcnow())
        s.add(rv)
        s.flush()
        return review_json(rv)


def review_json(rv: Any) -> dict[str, Any]:
    """A review as JSON; ``rv`` is a :class:`Review` or a row with its columns by name."""
    return {"id": rv.id, "shape_id": rv.shape_id, "decision": rv.decision, "note": rv.note,
            "created_at": utc_iso(rv.created_at)}  # fmt: skip


def reviews_of(factory: sessionmaker[Session], shape_id: int) -> list[dict[str, Any]]:
    """A shape's reviews, newest first."""
    with factory() as s:
        rows = s.scalars(select(Review).where(Review.shape_id == shape_id).order_by(Review.id.desc())).all()
        return [review_json(r) for r in rows]


def image_object(factory: sessionmaker[Session], image_id: int) -> tuple[str, str]:
    """(store key, source) of an image; InputError when there is no such image or it was not stored."""
    with factory() as s:
        im = s.get(Image, image_id)
        if im is None or not im.store_key:
            raise InputError(f"image {image_id}", "no such stored image in the catalogue")
        return im.store_key, im.source


def catalogue_gauges(factory: sessionmaker[Session]) -> dict[str, Any]:
    """Runs by status, shapes and accepted shapes: what ``/metrics`` exports."""
    with factory() as s:
        by_status = dict(s.execute(select(Run.status, func.count()).group_by(Run.status)).tuples().all())
        n_shapes = int(s.scalar(select(func.count()).select_from(Shape)) or 0)
        n_acc = int(s.scalar(select(func.count()).select_from(Shape).where(Shape.accepted.is_(True))) or 0)
    return {"runs": {str(k): int(v) for k, v in by_status.items()}, "shapes": n_shapes, "accepted": n_acc}
