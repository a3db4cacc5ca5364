"""The first release's schema: students, quiz attempts, chapter visits, sim runs, submissions.

Revision ID: 0001
Revises:
"""
import sqlalchemy as sa
from alembic import op

revision = "0001"
down_revision = None
branch_labels = None
depends_on = None

TS = sa.DateTime(timezone=True)


def upgrade() -> None:
    op.create_table(
        "students",
        sa.Column("id", sa.String(32), primary_key=True),
        sa.Column("name", sa.String(200), nullable=False),
        sa.Column("email", sa.String(320), nullable=True),
        sa.Column("token_hash", sa.String(64), nullable=False),
        sa.Column("created_at", TS, nullable=False),
    )
    op.create_index("ix_students_token_hash", "students", ["token_hash"], unique=True)
    op.create_table(
        "quiz_attempts",
        sa.Column("id", sa.Integer, primary_key=True, autoincrement=True),
        sa.Column("student_id", sa.String(32), sa.ForeignKey("students.id"), nullable=False),
        sa.Column("quiz_id", sa.String(32), nullable=False),
        sa.Column("choice", sa.Integer, nullable=False),
        sa.Column("correct", sa.Boolean, nullable=False),
        sa.Column("created_at", TS, nullable=False),
    )
    op.create_index("ix_quiz_attempts_student_id", "quiz_attempts", ["student_id"])
    op.create_index("ix_quiz_attempts_quiz_id", "quiz_attempts", ["quiz_id"])
    op.create_table(
        "chapter_visits",
        sa.Column("student_id", sa.String(32), sa.ForeignKey("students.id"), primary_key=True),
        sa.Column("chapter_id", sa.Integer, primary_key=True),
        sa.Column("first_at", TS, nullable=False),
    )
    op.create_table(
        "sim_runs",
        sa.Column("student_id", sa.String(32), sa.ForeignKey("students.id"), primary_key=True),
        sa.Column("sim_id", sa.String(32), primary_key=True),
        sa.Column("runs", sa.Integer, nullable=False),
        sa.Column("last_at", TS, nullable=False),
    )
    op.create_table(
        "submissions",
        sa.Column("id", sa.String(32), primary_key=True),
        sa.Column("lab_id", sa.String(64), nullable=False),
        sa.Column("student_id", sa.String(32), sa.ForeignKey("students.id"), nullable=False),
        sa.Column("code", sa.Text, nullable=False),
        sa.Column("status", sa.String(16), nullable=False),
        sa.Column("score", sa.Float, nullable=False),
        sa.Column("max_score", sa.Float, nullable=False),
        sa.Column("result", sa.JSON, nullable=False),
        sa.Column("created_at", TS, nullable=False),
    )
    op.create_index("ix_submissions_lab_id", "submissions", ["lab_id"])
    op.create_index("ix_submissions_student_id", "submissions", ["student_id"])
    op.create_index("ix_submissions_created_at", "submissions", ["created_at"])


def downgrade() -> None:
    for table in ("submissions", "sim_runs", "chapter_visits", "quiz_attempts", "students"):
        op.drop_table(table)
