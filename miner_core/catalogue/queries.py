"""What people ask of the catalogue: shapes by prompt, run, acceptance and error; one shape; the runs."""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

from sqlalchemy import func, select
from sqlalchemy.orm import Session, sessionmaker

from miner_core.catalogue.models import Cluster, Image, Pose, Run, Shape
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
    """Everything about one shape: its row, run, cluster, object keys and every pose with its image."""
    with factory() as s:
        sh = s.get(Shape, shape_id)
        if sh is None:
            raise InputError(f"shape {shape_id}", "no such shape in the catalogue")
        cl = sh.cluster
        poses = s.execute(select(Pose, Image).join(Image, Pose.image_id == Image.id).where(Pose.shape_id == sh.id))
        return {
            "id": sh.id,
            "run": cl.run.name,
            "prompt": cl.run.prompt,
            "cluster": {"label": cl.label, "threshold": cl.threshold, "size": cl.size},
            "reprojection_loss": sh.reprojection_loss,
            "one_minus_iou": sh.one_minus_iou,
            "accepted": sh.accepted,
            "field_backend": sh.field_backend,
            "mesh_keys": sh.mesh_keys,
            "thumbnail_keys": sh.thumbnail_keys,
            "timings": sh.timings,
            "metrics": sh.metrics,
            "created_at": sh.created_at.isoformat() if sh.created_at else None,
            "poses": [
                {
                    "image": im.source,
                    "sha256": im.sha256,
                    "R": p.R,
                    "t": p.t,
                    "K": p.K,
                    "reprojection_loss": p.reprojection_loss,
                    "one_minus_iou": p.one_minus_iou,
                }
                for p, im in poses.all()
            ],
        }


def list_runs(factory: sessionmaker[Session]) -> list[dict[str, Any]]:
    """Every run, newest first, with its image, cluster and shape counts from the rows themselves."""
    with factory() as s:
        n_img = dict(s.execute(select(Image.run_id, func.count()).group_by(Image.run_id)).tuples().all())
        n_cl = dict(s.execute(select(Cluster.run_id, func.count()).group_by(Cluster.run_id)).tuples().all())
        n_sh = dict(
            s.execute(
                select(Cluster.run_id, func.count())
                .join(Shape, Shape.cluster_id == Cluster.id)
                .group_by(Cluster.run_id)
            )
            .tuples()
            .all()
        )
        return [
            {
                "name": r.name,
                "source_kind": r.source_kind,
                "prompt": r.prompt,
                "source": r.source,
                "status": r.status,
                "started_at": r.started_at.isoformat() if r.started_at else None,
                "ended_at": r.ended_at.isoformat() if r.ended_at else None,
                "images": int(n_img.get(r.id, 0)),
                "clusters": int(n_cl.get(r.id, 0)),
                "shapes": int(n_sh.get(r.id, 0)),
                "fallbacks": r.fallbacks,
            }
            for r in s.scalars(select(Run).order_by(Run.started_at.desc(), Run.id.desc()))
        ]
