"""Class server: roster students (personal join codes, e-mail keys), regrade time, indexes
for the instructor's queries.

Revision ID: 0002
Revises: 0001
"""
import sqlalchemy as sa
from alembic import op

revision = "0002"
down_revision = "0001"
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table("students") as batch:
        batch.add_column(sa.Column("join_hash", sa.String(64), nullable=True))
        batch.add_column(sa.Column("email_key", sa.String(320), nullable=True))
        batch.add_column(sa.Column("joined_at", sa.DateTime(timezone=True), nullable=True))
    # unique indexes, not constraints: no table rebuild on SQLite, the same on PostgreSQL
    op.create_index("ix_students_join_hash", "students", ["join_hash"], unique=True)
    op.create_index("ix_students_email_key", "students", ["email_key"], unique=True)
    # an e-mail already stored keys its (first) student, so a roster import finds them
    op.execute(
        "UPDATE students SET email_key = lower(email) WHERE email IS NOT NULL AND id IN "
        "(SELECT min(id) FROM students WHERE email IS NOT NULL GROUP BY lower(email))")
    with op.batch_alter_table("submissions") as batch:
        batch.add_column(sa.Column("regraded_at", sa.DateTime(timezone=True), nullable=True))
    op.create_index("ix_submissions_lab_student", "submissions", ["lab_id", "student_id"])
    op.create_index("ix_quiz_attempts_student_quiz", "quiz_attempts",
                    ["student_id", "quiz_id", "id"])


def downgrade() -> None:
    op.drop_index("ix_quiz_attempts_student_quiz", "quiz_attempts")
    op.drop_index("ix_submissions_lab_student", "submissions")
    with op.batch_alter_table("submissions") as batch:
        batch.drop_column("regraded_at")
    op.drop_index("ix_students_email_key", "students")
    op.drop_index("ix_students_join_hash", "students")
    with op.batch_alter_table("students") as batch:
        batch.drop_column("joined_at")
        batch.drop_column("email_key")
        batch.drop_column("join_hash")
