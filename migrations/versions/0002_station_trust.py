"""What the operator must be able to trust: each trial's subtask source, executed order,
deepest depth and why it is incomplete; the protocol's re-queue rule; the model gate's
evaluation and the reason for an activation below its floor.

Revision ID: 0002_station_trust
Revises: 0001_initial_schema
Create Date: 2026-12-18
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0002_station_trust"
down_revision: str | Sequence[str] | None = "0001_initial_schema"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

REQUEUE = sa.Enum(
    "next", "end", name="requeue", native_enum=False, create_constraint=True, length=32
)


def upgrade() -> None:
    with op.batch_alter_table("trials") as batch:
        batch.add_column(sa.Column("subtask_source", sa.String(length=200), nullable=True))
        batch.add_column(sa.Column("run_index", sa.Integer(), nullable=True))
        batch.add_column(sa.Column("max_depth_m", sa.Float(), nullable=True))
        batch.add_column(sa.Column("incomplete_reason", sa.Text(), nullable=True))
    with op.batch_alter_table("protocols") as batch:
        batch.add_column(sa.Column("requeue", REQUEUE, nullable=False, server_default="next"))
    with op.batch_alter_table("classifier_models") as batch:
        batch.add_column(sa.Column("evaluation", sa.JSON(), nullable=True))
        batch.add_column(sa.Column("activation_reason", sa.Text(), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table("classifier_models") as batch:
        batch.drop_column("activation_reason")
        batch.drop_column("evaluation")
    with op.batch_alter_table("protocols") as batch:
        batch.drop_constraint(op.f("ck_protocols_requeue"), type_="check")
        batch.drop_column("requeue")
    with op.batch_alter_table("trials") as batch:
        batch.drop_column("incomplete_reason")
        batch.drop_column("max_depth_m")
        batch.drop_column("run_index")
        batch.drop_column("subtask_source")
