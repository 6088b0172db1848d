"""Initial catalogue: runs, images, clusters, shapes, poses (generated from the models, then reviewed).

Revision ID: 0001
Revises:
Create Date: 2026-12-14 16:55:09.421574

"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

# revision identifiers, used by Alembic.
revision: str = "0001"
down_revision: str | Sequence[str] | None = None
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    """Upgrade schema."""
    _create_runs()
    _create_clusters()
    _create_images()
    _create_shapes()
    _create_poses()


def _create_runs() -> None:
    """Table ``runs`` (one mining run each) and its index on ``prompt``."""
    op.create_table(
        "runs",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("name", sa.String(length=200), nullable=False),
        sa.Column("source_kind", sa.String(length=20), nullable=False),
        sa.Column("prompt", sa.String(length=500), nullable=True),
        sa.Column("source", sa.Text(), nullable=True),
        sa.Column("settings", sa.JSON(), nullable=False),
        sa.Column("status", sa.String(length=20), nullable=False),
        sa.Column("started_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("ended_at", sa.DateTime(timezone=True), nullable=True),
        sa.Column("versions", sa.JSON(), nullable=False),
        sa.Column("fallbacks", sa.JSON(), nullable=False),
        sa.Column("counts", sa.JSON(), nullable=False),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_runs")),
        sa.UniqueConstraint("name", name=op.f("uq_runs_name")),
    )
    with op.batch_alter_table("runs", schema=None) as batch_op:
        batch_op.create_index(batch_op.f("ix_runs_prompt"), ["prompt"], unique=False)


def _create_clusters() -> None:
    """Table ``clusters`` (image clusters of a run) and its index on ``run_id``."""
    op.create_table(
        "clusters",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("run_id", sa.Integer(), nullable=False),
        sa.Column("label", sa.Integer(), nullable=False),
        sa.Column("threshold", sa.Float(), nullable=False),
        sa.Column("size", sa.Integer(), nullable=False),
        sa.ForeignKeyConstraint(["run_id"], ["runs.id"], name=op.f("fk_clusters_run_id_runs"), ondelete="CASCADE"),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_clusters")),
        sa.UniqueConstraint("run_id", "label", name="uq_clusters_run_label"),
    )
    with op.batch_alter_table("clusters", schema=None) as batch_op:
        batch_op.create_index(batch_op.f("ix_clusters_run_id"), ["run_id"], unique=False)


def _create_images() -> None:
    """Table ``images`` (the images of a run, each in at most one cluster) and its indexes."""
    op.create_table(
        "images",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("run_id", sa.Integer(), nullable=False),
        sa.Column("source", sa.Text(), nullable=False),
        sa.Column("sha256", sa.String(length=64), nullable=False),
        sa.Column("phash", sa.String(length=32), nullable=True),
        sa.Column("width", sa.Integer(), nullable=True),
        sa.Column("height", sa.Integer(), nullable=True),
        sa.Column("store_key", sa.String(length=200), nullable=True),
        sa.Column("status", sa.String(length=20), nullable=False),
        sa.Column("reason", sa.Text(), nullable=True),
        sa.Column("caption", sa.Text(), nullable=True),
        sa.Column("licence", sa.String(length=200), nullable=True),
        sa.Column("attribution", sa.Text(), nullable=True),
        sa.Column("cluster_id", sa.Integer(), nullable=True),
        sa.ForeignKeyConstraint(
            ["cluster_id"], ["clusters.id"], name=op.f("fk_images_cluster_id_clusters"), ondelete="SET NULL"
        ),
        sa.ForeignKeyConstraint(["run_id"], ["runs.id"], name=op.f("fk_images_run_id_runs"), ondelete="CASCADE"),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_images")),
        sa.UniqueConstraint("run_id", "sha256", name="uq_images_run_sha256"),
    )
    with op.batch_alter_table("images", schema=None) as batch_op:
        batch_op.create_index(batch_op.f("ix_images_cluster_id"), ["cluster_id"], unique=False)
        batch_op.create_index(batch_op.f("ix_images_run_id"), ["run_id"], unique=False)


def _create_shapes() -> None:
    """Table ``shapes`` (at most one reconstructed shape per cluster) and its indexes."""
    op.create_table(
        "shapes",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("cluster_id", sa.Integer(), nullable=False),
        sa.Column("mesh_keys", sa.JSON(), nullable=False),
        sa.Column("thumbnail_keys", sa.JSON(), nullable=False),
        sa.Column("reprojection_loss", sa.Float(), nullable=False),
        sa.Column("one_minus_iou", sa.Float(), nullable=False),
        sa.Column("accepted", sa.Boolean(), nullable=False),
        sa.Column("field_backend", sa.String(length=20), nullable=False),
        sa.Column("timings", sa.JSON(), nullable=False),
        sa.Column("metrics", sa.JSON(), nullable=True),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.ForeignKeyConstraint(
            ["cluster_id"], ["clusters.id"], name=op.f("fk_shapes_cluster_id_clusters"), ondelete="CASCADE"
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_shapes")),
        sa.UniqueConstraint("cluster_id", name=op.f("uq_shapes_cluster_id")),
    )
    with op.batch_alter_table("shapes", schema=None) as batch_op:
        batch_op.create_index("ix_shapes_accepted_error", ["accepted", "reprojection_loss"], unique=False)
        batch_op.create_index("ix_shapes_error", ["reprojection_loss"], unique=False)


def _create_poses() -> None:
    """Table ``poses`` (the camera of an image relative to a shape) and its indexes."""
    op.create_table(
        "poses",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("image_id", sa.Integer(), nullable=False),
        sa.Column("shape_id", sa.Integer(), nullable=False),
        sa.Column("R", sa.JSON(), nullable=False),
        sa.Column("t", sa.JSON(), nullable=False),
        sa.Column("K", sa.JSON(), nullable=False),
        sa.Column("reprojection_loss", sa.Float(), nullable=True),
        sa.Column("one_minus_iou", sa.Float(), nullable=True),
        sa.ForeignKeyConstraint(["image_id"], ["images.id"], name=op.f("fk_poses_image_id_images"), ondelete="CASCADE"),
        sa.ForeignKeyConstraint(["shape_id"], ["shapes.id"], name=op.f("fk_poses_shape_id_shapes"), ondelete="CASCADE"),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_poses")),
        sa.UniqueConstraint("image_id", "shape_id", name="uq_poses_image_shape"),
    )
    with op.batch_alter_table("poses", schema=None) as batch_op:
        batch_op.create_index(batch_op.f("ix_poses_image_id"), ["image_id"], unique=False)
        batch_op.create_index(batch_op.f("ix_poses_shape_id"), ["shape_id"], unique=False)


def downgrade() -> None:
    """Downgrade schema."""
    with op.batch_alter_table("poses", schema=None) as batch_op:
        batch_op.drop_index(batch_op.f("ix_poses_shape_id"))
        batch_op.drop_index(batch_op.f("ix_poses_image_id"))

    op.drop_table("poses")
    with op.batch_alter_table("shapes", schema=None) as batch_op:
        batch_op.drop_index("ix_shapes_error")
        batch_op.drop_index("ix_shapes_accepted_error")

    op.drop_table("shapes")
    with op.batch_alter_table("images", schema=None) as batch_op:
        batch_op.drop_index(batch_op.f("ix_images_run_id"))
        batch_op.drop_index(batch_op.f("ix_images_cluster_id"))

    op.drop_table("images")
    with op.batch_alter_table("clusters", schema=None) as batch_op:
        batch_op.drop_index(batch_op.f("ix_clusters_run_id"))

    op.drop_table("clusters")
    with op.batch_alter_table("runs", schema=None) as batch_op:
        batch_op.drop_index(batch_op.f("ix_runs_prompt"))

    op.drop_table("runs")
