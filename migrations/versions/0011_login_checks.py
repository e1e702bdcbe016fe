"""login throttle: password checks in flight have rows of their own

``login_throttle`` now counts failed password checks only; an attempt whose check is still
running is a ``login_checks`` row (deleted when the check ends), so parallel right passwords
are no longer counted as failures while 30 parallel wrong ones still get at most 5 checks
(backend/services/throttle.py). Past counters are kept: they counted at least the failures.

Revision ID: 0011
Revises: 0010
Create Date: 2026-12-24 22:00:00
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = '0011'
down_revision: str | None = '0010'
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    op.create_table('login_checks',
    sa.Column('id', sa.Integer(), nullable=False),
    sa.Column('pair_key', sa.String(length=200), nullable=False),
    sa.Column('addr_key', sa.String(length=200), nullable=False),
    sa.Column('user_key', sa.String(length=200), nullable=False),
    sa.Column('started_at', sa.DateTime(timezone=True), nullable=False),
    sa.PrimaryKeyConstraint('id', name=op.f('pk_login_checks'))
    )
    with op.batch_alter_table('login_checks', schema=None) as batch_op:
        batch_op.create_index(batch_op.f('ix_login_checks_started_at'), ['started_at'],
                              unique=False)


def downgrade() -> None:
    with op.batch_alter_table('login_checks', schema=None) as batch_op:
        batch_op.drop_index(batch_op.f('ix_login_checks_started_at'))
    op.drop_table('login_checks')
