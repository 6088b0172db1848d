"""Filing mined results: objects first, then the rows of one cluster in one transaction, as upserts.

Protocol (:func:`file_cluster`): every object of the cluster (meshes, thumbnails) is written to the store
under its content key; only then are the cluster's rows (cluster, its images' membership, shape, poses)
written in a single transaction. A failure before the commit leaves no row, so no row ever points at a
missing object; objects written before a failure are unreferenced and ``shapeminer store gc`` finds them.
Rows are upserts on their natural keys (run + image sha256, run + cluster label, cluster, image + shape),
so filing the same result twice adds nothing; two processes filing at once are serialised by the unique
constraints (the loser of an insert race rolls back and retries as an update).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, TypeVar

from sqlalchemy import select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session, sessionmaker

from miner_core.catalogue.models import Cluster, Image, Pose, Run, Shape
from miner_core.errors import InputError
from miner_core.store.base import Store

T = TypeVar("T")


@dataclass(frozen=True)
class ImageRecord:
    """An image of a run as the acquisition stage saw it."""

    source: str
    sha256: str
    width: int | None = None
    height: int | None = None
    store_key: str | None = None
    status: str = "ok"
    reason: str | None = None
    phash: str | None = None
    caption: str | None = None
    licence: str | None = None
    attribution: str | None = None


@dataclass(frozen=True)
class PoseRecord:
    """The camera of one image (by its sha256): R (3, 3), t (3,), K (3, 3) as nested lists of floats."""

    image_sha256: str
    R: list[list[float]]
    t: list[float]
    K: list[list[float]]
    reprojection_loss: float | None = None
    one_minus_iou: float | None = None


@dataclass(frozen=True)
class ShapeRecord:
    """A reconstructed mesh: encoded files per format, thumbnails (PNG bytes), scores and poses."""

    meshes: dict[str, bytes]
    reprojection_loss: float
    one_minus_iou: float
    accepted: bool
    field_backend: str
    views_disagreeing: float | None = None
    rejected_reason: str | None = None
    mirror_asymmetry: float | None = None
    thumbnails: list[bytes] = field(default_factory=list)
    timings: dict[str, Any] = field(default_factory=dict)
    metrics: dict[str, Any] | None = None
    poses: list[PoseRecord] = field(default_factory=list)
    left_out: dict[str, str] = field(default_factory=dict)  # image sha256 -> why the reconstruction left it out


@dataclass(frozen=True)
class ClusterRecord:
    """A cluster of a run: its label, threshold, member images (sha256) and, when reconstructed, its shape."""

    label: int
    threshold: float
    image_sha256: list[str]
    shape: ShapeRecord | None = None


def _retrying(factory: sessionmaker[Session], work: Callable[[Session], T], attempts: int = 3) -> T:
    """Run ``work`` in a transaction; on a unique-constraint race, roll back and run it again."""
    for attempt in range(attempts):
        with factory() as session:
            try:
                with session.begin():
                    return work(session)
            except IntegrityError:
                if attempt == attempts - 1:
                    raise
    raise AssertionError("unreachable")


def ensure_run(
    factory: sessionmaker[Session],
    name: str,
    source_kind: str,
    prompt: str | None = None,
    source: str | None = None,
    settings: dict[str, Any] | None = None,
    versions: dict[str, Any] | None = None,
) -> int:
    """The id of run ``name``, created when new (an existing run keeps its rows)."""
    if source_kind not in ("prompt", "folder", "urls"):
        raise InputError("source kind", f"must be prompt, folder or urls, got {source_kind!r}")

    def work(s: Session) -> int:
        run = s.scalar(select(Run).where(Run.name == name))
        if run is None:
            run = Run(
                name=name,
                source_kind=source_kind,
                prompt=prompt,
                source=source,
                settings=settings or {},
                versions=versions or {},
            )
            s.add(run)
            s.flush()
        return run.id

    return _retrying(factory, work)


def file_images(factory: sessionmaker[Session], run_id: int, images: Sequence[ImageRecord]) -> dict[str, int]:
    """Upsert a run's images by content; returns sha256 -> image id."""

    def work(s: Session) -> dict[str, int]:
        existing = {im.sha256: im for im in s.scalars(select(Image).where(Image.run_id == run_id))}
        for rec in images:
            row = existing.get(rec.sha256)
            if row is None:
                row = Image(run_id=run_id, sha256=rec.sha256, source=rec.source)
                s.add(row)
                existing[rec.sha256] = row
            for k in ("source", "width", "height", "store_key", "status", "reason", "phash", "caption", "licence"):
                setattr(row, k, getattr(rec, k))
            row.attribution = rec.attribution
        s.flush()
        return {k: v.id for k, v in existing.items()}

    return _retrying(factory, work)


def file_cluster(factory: sessionmaker[Session], store: Store, run_id: int, rec: ClusterRecord) -> int:
    """File one cluster by the protocol of the module docstring; returns the cluster id."""
    mesh_keys: dict[str, str] = {}
    thumb_keys: list[str] = []
    if rec.shape is not None:  # objects first
        for fmt, data in sorted(rec.shape.meshes.items()):
            mesh_keys[fmt] = store.put(data, "meshes", f".{fmt}")
        thumb_keys = [store.put(png, "thumbnails", ".png") for png in rec.shape.thumbnails]

    def work(s: Session) -> int:
        images = {im.sha256: im for im in s.scalars(select(Image).where(Image.run_id == run_id))}
        missing = [h for h in rec.image_sha256 if h not in images]
        if missing:
            raise InputError(f"cluster {rec.label}", f"{len(missing)} member images are not filed (first {missing[0]})")
        cl = s.scalar(select(Cluster).where(Cluster.run_id == run_id, Cluster.label == rec.label))
        if cl is None:
            cl = Cluster(run_id=run_id, label=rec.label, threshold=rec.threshold, size=len(rec.image_sha256))
            s.add(cl)
        cl.threshold, cl.size = rec.threshold, len(rec.image_sha256)
        s.flush()
        for h in rec.image_sha256:
            images[h].cluster_id = cl.id
        if rec.shape is not None:
            sh = s.scalar(select(Shape).where(Shape.cluster_id == cl.id))
            if sh is None:
                sh = Shape(cluster_id=cl.id, reprojection_loss=0.0, one_minus_iou=0.0, field_backend="")
                s.add(sh)
            sh.mesh_keys, sh.thumbnail_keys = mesh_keys, thumb_keys
            sh.reprojection_loss, sh.one_minus_iou = rec.shape.reprojection_loss, rec.shape.one_minus_iou
            sh.accepted, sh.field_backend = rec.shape.accepted, rec.shape.field_backend
            sh.views_disagreeing, sh.rejected_reason = rec.shape.views_disagreeing, rec.shape.rejected_reason
            sh.mirror_asymmetry = rec.shape.mirror_asymmetry
            sh.timings, sh.metrics = rec.shape.timings, rec.shape.metrics
            unknown = sorted(set(rec.shape.left_out) - set(images))
            if unknown:
                raise InputError(f"cluster {rec.label}", f"left-out image that is not filed: {unknown[0]}")
            sh.left_out = dict(rec.shape.left_out)
            s.flush()
            poses = {p.image_id: p for p in s.scalars(select(Pose).where(Pose.shape_id == sh.id))}
            for pr in rec.shape.poses:
                if pr.image_sha256 not in images:
                    raise InputError(f"cluster {rec.label}", f"pose for an image that is not filed: {pr.image_sha256}")
                iid = images[pr.image_sha256].id
                row = poses.get(iid)
                if row is None:
                    row = Pose(image_id=iid, shape_id=sh.id, R=pr.R, t=pr.t, K=pr.K)
                    s.add(row)
                row.R, row.t, row.K = pr.R, pr.t, pr.K
                row.reprojection_loss, row.one_minus_iou = pr.reprojection_loss, pr.one_minus_iou
        s.flush()
        return cl.id

    return _retrying(factory, work)


def referenced_keys(factory: sessionmaker[Session]) -> set[str]:
    """Every store key a row points at (images, meshes, thumbnails)."""
    with factory() as s:
        keys = {k for k in s.scalars(select(Image.store_key)) if k}
        for mk, tk in s.execute(select(Shape.mesh_keys, Shape.thumbnail_keys)):
            keys.update(str(v) for v in (mk or {}).values())
            keys.update(str(v) for v in (tk or []))
    return keys


def unreferenced_objects(factory: sessionmaker[Session], store: Store) -> list[str]:
    """Objects in ``store`` that no row references (what ``shapeminer store gc`` lists)."""
    refs = referenced_keys(factory)
    return [k for k in store.keys() if k not in refs]
