"""job leases and idempotence keys (workers)

A job row gets the identity of its inputs (``dedup_key``, unique), the worker attempt that holds
it (``worker``) and how many attempts were made (``attempts``); a job produces at most one model
version (``model_versions.job_id`` unique) and one tuning result per reference
(``tuning_results (job_id, reference)`` unique), so a retried or duplicated task cannot insert
twice. See docs/workers.md.

Revision ID: 0002
Revises: 0001
Create Date: 2026-12-14 10:00:00
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = '0002'
down_revision: str | None = '0001'
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    with op.batch_alter_table('jobs', schema=None) as batch_op:
        batch_op.add_column(sa.Column('dedup_key', sa.String(length=200), nullable=True))
        batch_op.add_column(sa.Column('worker', sa.String(length=200), nullable=True))
        # existing rows get 0; the model has no server default, so it is dropped again below
        batch_op.add_column(sa.Column('attempts', sa.Integer(), nullable=False,
                                      server_default='0'))
        batch_op.create_unique_constraint(batch_op.f('uq_jobs_dedup_key'), ['dedup_key'])
    with op.batch_alter_table('jobs', schema=None) as batch_op:
        batch_op.alter_column('attempts', server_default=None)
    with op.batch_alter_table('model_versions', schema=None) as batch_op:
        batch_op.create_unique_constraint(batch_op.f('uq_model_versions_job_id'), ['job_id'])
    with op.batch_alter_table('tuning_results', schema=None) as batch_op:
        batch_op.create_unique_constraint(batch_op.f('uq_tuning_results_job_id_reference'),
                                          ['job_id', 'reference'])


def downgrade() -> None:
    with op.batch_alter_table('tuning_results', schema=None) as batch_op:
        batch_op.drop_constraint(batch_op.f('uq_tuning_results_job_id_reference'),
                                 type_='unique')
    with op.batch_alter_table('model_versions', schema=None) as batch_op:
        batch_op.drop_constraint(batch_op.f('uq_model_versions_job_id'), type_='unique')
    with op.batch_alter_table('jobs', schema=None) as batch_op:
        batch_op.drop_constraint(batch_op.f('uq_jobs_dedup_key'), type_='unique')
        batch_op.drop_column('attempts')
        batch_op.drop_column('worker')
        batch_op.drop_column('dedup_key')
