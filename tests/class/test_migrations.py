"""Storage (SPEC §8): the migrations own the schema; an older data dir is migrated in place
at start-up and keeps its data."""
from __future__ import annotations

import json
from datetime import datetime, timezone

import pytest
from alembic.autogenerate import compare_metadata
from alembic.migration import MigrationContext
from fastapi.testclient import TestClient
from sqlalchemy import create_engine, text

from server.auth import hash_token
from server.db import Base, Database
from server.migrations import current, head, upgrade

INSTRUCTOR = {"Authorization": "Bearer instructor-secret-for-tests"}
NOW = datetime(2026, 1, 5, 9, 30, tzinfo=timezone.utc).isoformat()


def first_release_data_dir(path, *, stamped: bool) -> None:
    """A data dir as the first release left it: revision 0001's tables with a class in them
    (``stamped=False``: made before migrations existed, so no alembic_version table)."""
    path.mkdir(parents=True)
    engine = create_engine(f"sqlite:///{path / 'lecture.db'}")
    upgrade(engine, "0001")
    with engine.begin() as conn:
        if not stamped:
            conn.execute(text("DROP TABLE alembic_version"))
        for sid, name, email in (("s1", "Ada", "ada@example.org"), ("s2", "Bob", None)):
            conn.execute(text("INSERT INTO students (id, name, email, token_hash, created_at) "
                              "VALUES (:i, :n, :e, :t, :c)"),
                         {"i": sid, "n": name, "e": email, "t": hash_token(f"tok-{sid}"), "c": NOW})
        conn.execute(text("INSERT INTO quiz_attempts (student_id, quiz_id, choice, correct, created_at) "
                          "VALUES ('s1', 'q0', 1, 0, :c), ('s1', 'q0', 2, 1, :c)"), {"c": NOW})
        conn.execute(text("INSERT INTO chapter_visits VALUES ('s1', 3, :c)"), {"c": NOW})
        conn.execute(text("INSERT INTO sim_runs VALUES ('s2', 'road', 4, :c)"), {"c": NOW})
        conn.execute(text("INSERT INTO submissions (id, lab_id, student_id, code, status, score, "
                          "max_score, result, created_at) VALUES ('sub1', 'mean-vs-mode', 's1', "
                          "'print(1)', 'graded', 7.5, 10, :r, :c)"),
                     {"r": json.dumps({"id": "sub1", "lab_id": "mean-vs-mode", "student_id": "s1",
                                       "status": "graded", "score": 7.5, "max_score": 10.0,
                                       "tests": [{"name": "t", "score": 7.5, "max_score": 10.0,
                                                  "output": "ok", "visibility": "visible"}],
                                       "execution_time": 0.01, "created_at": NOW,
                                       "outcome": None, "message": None}), "c": NOW})
    engine.dispose()


def test_migrations_build_exactly_the_models_schema(tmp_path):
    db = Database(f"sqlite:///{tmp_path / 'fresh.db'}")
    db.init()
    assert current(db.engine) == head()
    with db.engine.connect() as conn:
        diff = compare_metadata(MigrationContext.configure(conn, opts={"compare_type": True}),
                                Base.metadata)
    assert diff == []
    db.init()                                     # idempotent
    assert current(db.engine) == head()


@pytest.mark.parametrize("stamped", [True, False], ids=["at-0001", "before-migrations"])
def test_an_older_data_dir_is_migrated_in_place_and_keeps_its_data(app_factory, tmp_path, stamped):
    data = tmp_path / "old-data"
    first_release_data_dir(data, stamped=stamped)
    with TestClient(app_factory(data_dir=data)) as c:
        assert current(c.app.state.db.engine) == head()
        ada = {"Authorization": "Bearer tok-s1"}
        me = c.get("/api/me", headers=ada).json()
        assert me["name"] == "Ada" and me["progress"]["chapters_opened"] == [3]
        assert me["progress"]["quizzes"]["q0"]["first_choice"] == 1
        assert me["progress"]["labs"] == {"mean-vs-mode": 7.5}
        bob = c.get("/api/me", headers={"Authorization": "Bearer tok-s2"}).json()
        assert bob["progress"]["sim_runs"] == {"road": 4}
        assert c.get("/api/submissions/sub1", headers=ada).json()["score"] == 7.5
        roster = c.get("/api/instructor/students", headers=INSTRUCTOR).json()["students"]
        assert [s["name"] for s in roster] == ["Ada", "Bob"]
        # the old e-mail keys the student: importing the roster does not duplicate Ada
        r = c.post("/api/instructor/roster", content=b"Ada L.,ADA@example.org\n",
                   headers={**INSTRUCTOR, "Content-Type": "text/csv"})
        assert r.json()["existing"] == 1 and r.json()["students"][0]["id"] == "s1"
        # and new data goes in next to the old
        assert c.post("/api/quizzes/q1/answers", json={"choice": 0}, headers=ada).status_code == 200
    with TestClient(app_factory(data_dir=data)) as c:     # a second start changes nothing
        assert len(c.get("/api/instructor/students", headers=INSTRUCTOR).json()["students"]) == 2
        assert c.get("/api/me", headers={"Authorization": "Bearer tok-s1"}).json()["progress"]["quizzes"]["q1"]
