"""Run lifecycle: heartbeat, stage in progress, per-stage progress and timings, attempts, Prefect flow run;
runs indexed by status (the sweep and the ops page read the running ones).

Existing runs get no heartbeat, empty stages and one attempt.

Revision ID: 0003
Revises: 0002
Create Date: 2026-12-15 14:40:00.000000

"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

# revision identifiers, used by Alembic.
revision: str = "0003"
down_revision: str | Sequence[str] | None = "0002"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    """Upgrade schema."""
    with op.batch_alter_table("runs", schema=None) as batch_op:
        batch_op.add_column(sa.Column("heartbeat_at", sa.DateTime(timezone=True), nullable=True))
        batch_op.add_column(sa.Column("stage", sa.String(length=20), nullable=True))
        batch_op.add_column(sa.Column("stages", sa.JSON(), nullable=False, server_default=sa.text("'{}'")))
        batch_op.add_column(sa.Column("attempts", sa.Integer(), nullable=False, server_default=sa.text("1")))
        batch_op.add_column(sa.Column("flow_run_id", sa.String(length=64), nullable=True))
        batch_op.create_index(batch_op.f("ix_runs_status"), ["status"], unique=False)


def downgrade() -> None:
    """Downgrade schema."""
    with op.batch_alter_table("runs", schema=None) as batch_op:
        batch_op.drop_index(batch_op.f("ix_runs_status"))
        batch_op.drop_column("flow_run_id")
        batch_op.drop_column("attempts")
        batch_op.drop_column("stages")
        batch_op.drop_column("stage")
        batch_op.drop_column("heartbeat_at")
