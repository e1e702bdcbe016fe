"""the clinic's rest between runs (s): the server refuses a run until it has passed

Revision ID: 0010
Revises: 0009
Create Date: 2026-12-24 22:00:00
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = '0010'
down_revision: str | None = '0009'
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    # existing clinics get the protocol's 3 min (nmes.paper.REST_BETWEEN_RUNS_S)
    with op.batch_alter_table('clinics', schema=None) as batch_op:
        batch_op.add_column(sa.Column('rest_between_runs_s', sa.Float(), nullable=False,
                                      server_default='180'))


def downgrade() -> None:
    with op.batch_alter_table('clinics', schema=None) as batch_op:
        batch_op.drop_column('rest_between_runs_s')
