"""Shapes record their asymmetry about their best vertical mirror plane (the symmetry check of the filter).

Existing shapes get no figure (they were filed before the check).

Revision ID: 0005
Revises: 0004
Create Date: 2026-12-21 15:30:00.000000

"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

# revision identifiers, used by Alembic.
revision: str = "0005"
down_revision: str | Sequence[str] | None = "0004"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    """Upgrade schema."""
    with op.batch_alter_table("shapes", schema=None) as batch_op:
        batch_op.add_column(sa.Column("mirror_asymmetry", sa.Float(), nullable=True))


def downgrade() -> None:
    """Downgrade schema."""
    with op.batch_alter_table("shapes", schema=None) as batch_op:
        batch_op.drop_column("mirror_asymmetry")
