"""Shapes record the share of their views that disagree with the others and, when not accepted, why.

Existing shapes get no figure and no reason (they were filed before the check).

Revision ID: 0004
Revises: 0003
Create Date: 2026-12-20 16:00:00.000000

"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

# revision identifiers, used by Alembic.
revision: str = "0004"
down_revision: str | Sequence[str] | None = "0003"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    """Upgrade schema."""
    with op.batch_alter_table("shapes", schema=None) as batch_op:
        batch_op.add_column(sa.Column("views_disagreeing", sa.Float(), nullable=True))
        batch_op.add_column(sa.Column("rejected_reason", sa.String(length=200), nullable=True))


def downgrade() -> None:
    """Downgrade schema."""
    with op.batch_alter_table("shapes", schema=None) as batch_op:
        batch_op.drop_column("rejected_reason")
        batch_op.drop_column("views_disagreeing")
