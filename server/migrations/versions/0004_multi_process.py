"""Several processes on one database: the grading queue, shared rate-limit buckets, shared
values (join code, instructor token), process heartbeats, live sessions, regrade progress.

Revision ID: 0004
Revises: 0003
"""
import sqlalchemy as sa
from alembic import op

revision = "0004"
down_revision = "0003"
branch_labels = None
depends_on = None

TS = sa.DateTime(timezone=True)
IN_QUEUE = sa.text("state IN ('queued', 'running') AND kind = 'grade'")


def upgrade() -> None:
    op.create_table(
        "grade_jobs",
        sa.Column("id", sa.Integer, primary_key=True, autoincrement=True),
        sa.Column("submission_id", sa.String(32), nullable=False),
        sa.Column("kind", sa.String(16), nullable=False),
        sa.Column("lab_id", sa.String(64), nullable=False),
        sa.Column("student_id", sa.String(32), nullable=False),
        sa.Column("address", sa.String(64), nullable=False),
        sa.Column("code", sa.Text, nullable=False),
        sa.Column("seed", sa.BigInteger, nullable=True),
        sa.Column("state", sa.String(16), nullable=False),
        sa.Column("attempts", sa.Integer, nullable=False),
        sa.Column("worker", sa.String(80), nullable=True),
        sa.Column("created_at", TS, nullable=False),
        sa.Column("started_at", TS, nullable=True),
        sa.Column("heartbeat_at", sa.Float, nullable=True),
        sa.Column("finished_at", TS, nullable=True),
        sa.Column("seconds", sa.Float, nullable=True),
        sa.Column("result", sa.JSON, nullable=True),
        sa.Column("error", sa.Text, nullable=True),
    )
    op.create_index("ix_grade_jobs_submission_id", "grade_jobs", ["submission_id"])
    op.create_index("ix_grade_jobs_state_id", "grade_jobs", ["state", "id"])
    op.create_index("ix_grade_jobs_student_created", "grade_jobs", ["student_id", "created_at"])
    op.create_index("ix_grade_jobs_one_in_queue", "grade_jobs", ["student_id"], unique=True,
                    postgresql_where=IN_QUEUE, sqlite_where=IN_QUEUE)
    op.create_table(
        "rate_buckets",
        sa.Column("name", sa.String(32), primary_key=True),
        sa.Column("key", sa.String(200), primary_key=True),
        sa.Column("tokens", sa.Float, nullable=False),
        sa.Column("at", sa.Float, nullable=False),
    )
    op.create_table(
        "shared_values",
        sa.Column("key", sa.String(64), primary_key=True),
        sa.Column("value", sa.Text, nullable=False),
    )
    op.create_table(
        "server_nodes",
        sa.Column("node", sa.String(80), primary_key=True),
        sa.Column("kind", sa.String(16), nullable=False),
        sa.Column("seen_at", sa.Float, nullable=False),
        sa.Column("started_at", sa.Float, nullable=False),
    )
    op.create_table(
        "live_sessions",
        sa.Column("node", sa.String(80), primary_key=True),
        sa.Column("sid", sa.String(32), primary_key=True),
        sa.Column("sim", sa.String(32), nullable=False),
        sa.Column("student_id", sa.String(32), nullable=True),
        sa.Column("since", sa.Float, nullable=False),
        sa.Column("running", sa.Boolean, nullable=False),
    )
    op.create_table(
        "regrade_runs",
        sa.Column("id", sa.String(32), primary_key=True),
        sa.Column("lab_id", sa.String(64), nullable=False),
        sa.Column("status", sa.JSON, nullable=False),
        sa.Column("updated_at", TS, nullable=False),
    )


def downgrade() -> None:
    for table in ("regrade_runs", "live_sessions", "server_nodes", "shared_values",
                  "rate_buckets", "grade_jobs"):
        op.drop_table(table)
