"""clinics.timezone: the time zone a clinic's pages show times in

Times are stored in UTC; the pages show them in the clinic's IANA time zone (an admin sets
it on the clinics page). Existing clinics get "UTC", which is what they showed before.

Revision ID: 0012
Revises: 0011
Create Date: 2026-12-24 22:00:00
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = '0012'
down_revision: str | None = '0011'
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    with op.batch_alter_table("clinics") as batch:
        batch.add_column(sa.Column("timezone", sa.String(64), nullable=False,
                                   server_default="UTC"))


def downgrade() -> None:
    with op.batch_alter_table("clinics") as batch:
        batch.drop_column("timezone")
