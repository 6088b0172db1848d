"""Shapes record the images of their cluster that the reconstruction left out, and why (sha256 -> reason).

Existing shapes get none (they were filed before it was recorded).

Revision ID: 0006
Revises: 0005
Create Date: 2026-12-25 04:45:00.000000

"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

# revision identifiers, used by Alembic.
revision: str = "0006"
down_revision: str | Sequence[str] | None = "0005"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    """Upgrade schema."""
    with op.batch_alter_table("shapes", schema=None) as batch_op:
        batch_op.add_column(sa.Column("left_out", sa.JSON(), nullable=True))


def downgrade() -> None:
    """Downgrade schema."""
    with op.batch_alter_table("shapes", schema=None) as batch_op:
        batch_op.drop_column("left_out")
