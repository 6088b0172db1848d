"""The shape catalogue's tables (SQLAlchemy 2, typed ``Mapped[...]``); the same on SQLite and PostgreSQL.

Runs file images; images fall into clusters; a cluster yields at most one shape; a pose ties an image to
the shape reconstructed from it; a review records a person's verdict on a shape. Arrays (R 3x3, t 3,
K 3x3) are JSON lists of floats: Python floats are IEEE doubles and JSON keeps their shortest round-trip
repr, so float64 values come back bit-exact.
Large objects (meshes, thumbnails, images) live in the object store; rows hold their content-addressed
keys. Uniqueness keys make a rerun an upsert: an image is unique per run and content (sha256), a cluster
per run and label, a shape per cluster, a pose per image and shape.
"""

from __future__ import annotations

from datetime import UTC, datetime
from typing import Any, ClassVar

from sqlalchemy import JSON, DateTime, Float, ForeignKey, Index, Integer, MetaData, String, Text, UniqueConstraint
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column, relationship


def utcnow() -> datetime:
    return datetime.now(UTC)


class Base(DeclarativeBase):
    """Declarative base of the catalogue; ``Base.metadata`` is what the migrations build."""

    type_annotation_map: ClassVar[dict[Any, Any]] = {dict[str, Any]: JSON, list[Any]: JSON}
    # constraint names fixed here, so that SQLite and PostgreSQL carry the same names
    metadata = MetaData(
        naming_convention={
            "ix": "ix_%(column_0_label)s",
            "uq": "uq_%(table_name)s_%(column_0_name)s",
            "ck": "ck_%(table_name)s_%(constraint_name)s",
            "fk": "fk_%(table_name)s_%(column_0_name)s_%(referred_table_name)s",
            "pk": "pk_%(table_name)s",
        }
    )


class Run(Base):
    """One mining run: its source (a prompt, a folder or a URL list), settings snapshot, status and counts,
    and its lifecycle (heartbeat, stage progress and timings; :mod:`miner_core.catalogue.lifecycle`)."""

    __tablename__ = "runs"

    id: Mapped[int] = mapped_column(primary_key=True)
    name: Mapped[str] = mapped_column(String(200), unique=True)
    source_kind: Mapped[str] = mapped_column(String(20))  # prompt | folder | urls
    prompt: Mapped[str | None] = mapped_column(String(500), index=True)
    source: Mapped[str | None] = mapped_column(Text)  # folder path or URL-list location
    settings: Mapped[dict[str, Any]] = mapped_column(default=dict)
    # queued | running | succeeded | failed | crashed (miner_core.catalogue.lifecycle)
    status: Mapped[str] = mapped_column(String(20), default="running", index=True)
    started_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)
    ended_at: Mapped[datetime | None] = mapped_column(DateTime(timezone=True))
    heartbeat_at: Mapped[datetime | None] = mapped_column(DateTime(timezone=True))  # the flow's last beat
    stage: Mapped[str | None] = mapped_column(String(20))  # the stage in progress, or the last one
    stages: Mapped[dict[str, Any]] = mapped_column(default=dict)  # per stage: done, total, seconds, ...
    attempts: Mapped[int] = mapped_column(Integer, default=0)  # starts of the run (a rerun resumes)
    flow_run_id: Mapped[str | None] = mapped_column(String(64))  # the Prefect flow run, when there is one
    versions: Mapped[dict[str, Any]] = mapped_column(default=dict)
    fallbacks: Mapped[list[Any]] = mapped_column(default=list)
    counts: Mapped[dict[str, Any]] = mapped_column(default=dict)

    images: Mapped[list[Image]] = relationship(back_populates="run", cascade="all, delete-orphan")
    clusters: Mapped[list[Cluster]] = relationship(back_populates="run", cascade="all, delete-orphan")


class Image(Base):
    """An image of a run: where it came from, its content hashes and size, its store key and status."""

    __tablename__ = "images"
    __table_args__ = (UniqueConstraint("run_id", "sha256", name="uq_images_run_sha256"),)

    id: Mapped[int] = mapped_column(primary_key=True)
    run_id: Mapped[int] = mapped_column(ForeignKey("runs.id", ondelete="CASCADE"), index=True)
    source: Mapped[str] = mapped_column(Text)  # URL or path
    sha256: Mapped[str] = mapped_column(String(64))
    phash: Mapped[str | None] = mapped_column(String(32))
    width: Mapped[int | None] = mapped_column(Integer)
    height: Mapped[int | None] = mapped_column(Integer)
    store_key: Mapped[str | None] = mapped_column(String(200))
    status: Mapped[str] = mapped_column(String(20), default="ok")  # ok | skipped | failed
    reason: Mapped[str | None] = mapped_column(Text)
    caption: Mapped[str | None] = mapped_column(Text)
    licence: Mapped[str | None] = mapped_column(String(200))
    attribution: Mapped[str | None] = mapped_column(Text)
    cluster_id: Mapped[int | None] = mapped_column(ForeignKey("clusters.id", ondelete="SET NULL"), index=True)

    run: Mapped[Run] = relationship(back_populates="images")
    cluster: Mapped[Cluster | None] = relationship(back_populates="images")
    poses: Mapped[list[Pose]] = relationship(back_populates="image", cascade="all, delete-orphan")


class Cluster(Base):
    """A group of a run's images that show one shape: its label, the threshold that formed it, its size."""

    __tablename__ = "clusters"
    __table_args__ = (UniqueConstraint("run_id", "label", name="uq_clusters_run_label"),)

    id: Mapped[int] = mapped_column(primary_key=True)
    run_id: Mapped[int] = mapped_column(ForeignKey("runs.id", ondelete="CASCADE"), index=True)
    label: Mapped[int] = mapped_column(Integer)
    threshold: Mapped[float] = mapped_column(Float)
    size: Mapped[int] = mapped_column(Integer)

    run: Mapped[Run] = relationship(back_populates="clusters")
    images: Mapped[list[Image]] = relationship(back_populates="cluster")
    shape: Mapped[Shape | None] = relationship(back_populates="cluster", cascade="all, delete-orphan")


class Shape(Base):
    """The mesh mined from a cluster: object keys per format, scores, whether it is accepted (and why not),
    timings."""

    __tablename__ = "shapes"
    __table_args__ = (
        Index("ix_shapes_accepted_error", "accepted", "reprojection_loss"),
        Index("ix_shapes_error", "reprojection_loss"),
    )

    id: Mapped[int] = mapped_column(primary_key=True)
    cluster_id: Mapped[int] = mapped_column(ForeignKey("clusters.id", ondelete="CASCADE"), unique=True)
    mesh_keys: Mapped[dict[str, Any]] = mapped_column(default=dict)  # format -> store key
    thumbnail_keys: Mapped[list[Any]] = mapped_column(default=list)
    reprojection_loss: Mapped[float] = mapped_column(Float)  # converged loss (the paper's filter)
    one_minus_iou: Mapped[float] = mapped_column(Float)
    accepted: Mapped[bool] = mapped_column(default=False)
    # share of the views the hull of the others leaves unexplained (None: filed before the check, or < 3 views)
    views_disagreeing: Mapped[float | None] = mapped_column(Float)
    # asymmetry about the best vertical mirror plane (None: filed before the check; miner_core.recon.symmetry)
    mirror_asymmetry: Mapped[float | None] = mapped_column(Float)
    rejected_reason: Mapped[str | None] = mapped_column(String(200))  # why it is not accepted
    field_backend: Mapped[str] = mapped_column(String(20))
    timings: Mapped[dict[str, Any]] = mapped_column(default=dict)
    metrics: Mapped[dict[str, Any] | None] = mapped_column(JSON)  # against ground truth, when known
    # the cluster's images the reconstruction left out: sha256 -> why (None: filed before it was recorded)
    left_out: Mapped[dict[str, Any] | None] = mapped_column(JSON)
    created_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)

    cluster: Mapped[Cluster] = relationship(back_populates="shape")
    poses: Mapped[list[Pose]] = relationship(back_populates="shape", cascade="all, delete-orphan")
    reviews: Mapped[list[Review]] = relationship(back_populates="shape", cascade="all, delete-orphan")


class Pose(Base):
    """The camera of one image under one shape (OpenCV, world-to-camera, the image's pixel frame)."""

    __tablename__ = "poses"
    __table_args__ = (UniqueConstraint("image_id", "shape_id", name="uq_poses_image_shape"),)

    id: Mapped[int] = mapped_column(primary_key=True)
    image_id: Mapped[int] = mapped_column(ForeignKey("images.id", ondelete="CASCADE"), index=True)
    shape_id: Mapped[int] = mapped_column(ForeignKey("shapes.id", ondelete="CASCADE"), index=True)
    R: Mapped[list[Any]] = mapped_column()
    t: Mapped[list[Any]] = mapped_column()
    K: Mapped[list[Any]] = mapped_column()
    reprojection_loss: Mapped[float | None] = mapped_column(Float)
    one_minus_iou: Mapped[float | None] = mapped_column(Float)

    image: Mapped[Image] = relationship(back_populates="poses")
    shape: Mapped[Shape] = relationship(back_populates="poses")


class Review(Base):
    """A person's verdict on a shape (``accept`` or ``reject``) with a note, recorded with its UTC time.

    Reviews are kept, never overwritten: the newest is the shape's current verdict. The automatic
    ``Shape.accepted`` flag (the reprojection-loss filter) is left as mined.
    """

    __tablename__ = "reviews"

    id: Mapped[int] = mapped_column(primary_key=True)
    shape_id: Mapped[int] = mapped_column(ForeignKey("shapes.id", ondelete="CASCADE"), index=True)
    decision: Mapped[str] = mapped_column(String(10))  # accept | reject
    note: Mapped[str] = mapped_column(Text, default="")
    created_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)

    shape: Mapped[Shape] = relationship(back_populates="reviews")
