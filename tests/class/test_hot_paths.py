"""The class's most frequent requests (SPEC §8, §10): what they may keep in memory — the
token cache, the visits written in batches — never shows a stale or lost answer."""
from __future__ import annotations

import asyncio
from types import SimpleNamespace

from sqlalchemy import func, select
from sqlalchemy.exc import OperationalError

from server.auth import Caller, TokenCache, token_cache
from server.db import ChapterVisit, QuizAttempt, utcnow
from server.routers.chapters import VisitRecorder, visit_recorder
from server.routers.quizzes import answer_writer


def stored_visits(client, student_id: str) -> list[int]:
    with client.app.state.db.session() as s:
        return sorted(s.scalars(select(ChapterVisit.chapter_id)
                                .where(ChapterVisit.student_id == student_id)))


def flush_visits(client) -> None:
    client.portal.call(visit_recorder(client.app.state).flush)


def test_a_visit_shows_at_once_and_is_stored_once(client, join, instructor):
    ada = join(client, "Ada")
    for _ in range(3):
        assert client.get("/api/chapters/3", headers=ada["headers"]).status_code == 200
    # before the batch is written: the student's progress and the roster show it already
    me = client.get("/api/me", headers=ada["headers"]).json()
    assert me["progress"]["chapters_opened"] == [3]
    roster = client.get("/api/instructor/students", headers=instructor).json()["students"]
    assert [s["chapters_opened"] for s in roster if s["id"] == ada["id"]] == [[3]]
    flush_visits(client)
    assert stored_visits(client, ada["id"]) == [3]
    client.get("/api/chapters/3", headers=ada["headers"])
    client.get("/api/chapters/5", headers=ada["headers"])
    flush_visits(client)
    assert stored_visits(client, ada["id"]) == [3, 5]
    assert client.get("/api/me", headers=ada["headers"]).json()["progress"]["chapters_opened"] == [3, 5]


def test_a_chapter_with_a_wrong_token_is_served_and_records_nothing(client, join):
    ada = join(client, "Ada")
    r = client.get("/api/chapters/2", headers={"Authorization": "Bearer not-a-token"})
    assert r.status_code == 200 and r.json()["id"] == 2 and r.json()["html"]
    assert visit_recorder(client.app.state).pending() == []
    assert client.get("/api/chapters/2").json()["prev"] == 1
    assert stored_visits(client, ada["id"]) == []


def test_a_rename_shows_at_once_although_the_caller_was_cached(client, join):
    ada = join(client, "Ada")
    assert client.get("/api/me", headers=ada["headers"]).json()["name"] == "Ada"
    assert client.patch("/api/me", json={"name": "Ada L."}, headers=ada["headers"]).json()["name"] == "Ada L."
    assert client.get("/api/me", headers=ada["headers"]).json()["name"] == "Ada L."
    r = client.patch("/api/me", json={"name": "   "}, headers=ada["headers"])
    assert r.status_code == 422 and "visible" in r.json()["detail"]
    assert client.patch("/api/me", json={"name": "x"}).status_code == 401


def test_an_acknowledged_answer_is_stored_and_counted(client, join):
    ada = join(client, "Ada")
    quiz = client.get("/api/quizzes").json()[0]
    for n in (1, 2):
        r = client.post(f"/api/quizzes/{quiz['id']}/answers", json={"choice": 0},
                        headers=ada["headers"])
        assert r.status_code == 200 and r.json()["attempt"] == n
        with client.app.state.db.session() as s:   # another connection sees it: committed
            assert s.scalar(select(func.count()).select_from(QuizAttempt)
                            .where(QuizAttempt.student_id == ada["id"])) == n
    assert client.post(f"/api/quizzes/{quiz['id']}/answers", json={"choice": 0}).status_code == 401
    bad = client.post(f"/api/quizzes/{quiz['id']}/answers", json={"choice": 0},
                      headers={"Authorization": "Bearer nope"})
    assert bad.status_code == 401 and "not valid" in bad.json()["detail"]


def test_answers_arriving_together_share_a_commit_each_acknowledged_after_it(client, join):
    students = [join(client, f"S{i}") for i in range(3)]
    writer = answer_writer(client.app.state)
    batches: list[int] = []
    write = writer._write

    def counted(rows: list[dict]) -> list[int]:
        batches.append(len(rows))
        return write(rows)
    writer._write = counted          # type: ignore[method-assign]

    async def answer_all() -> list[int]:
        return await asyncio.gather(*(
            writer.store({"student_id": s["id"], "quiz_id": "q1", "choice": k % 2,
                          "correct": False, "created_at": utcnow()})
            for k in range(2) for s in students))
    numbers = client.portal.call(answer_all)
    assert numbers == [1, 1, 1, 2, 2, 2]
    assert sum(batches) == 6 and len(batches) <= 2   # the first alone, the rest together
    with client.app.state.db.session() as s:
        assert s.scalar(select(func.count()).select_from(QuizAttempt)) == 6


def test_an_answer_whose_commit_failed_is_not_acknowledged(client, join):
    ada = join(client, "Ada")
    writer = answer_writer(client.app.state)

    def full_disk(rows: list[dict]) -> list[int]:
        raise OperationalError("COMMIT", {}, Exception("database or disk is full"))
    writer._write = full_disk        # type: ignore[method-assign]
    r = client.post("/api/quizzes/q1/answers", json={"choice": 0}, headers=ada["headers"])
    assert r.status_code == 503 and "nothing was changed" in r.json()["detail"]
    del writer._write
    r = client.post("/api/quizzes/q1/answers", json={"choice": 0}, headers=ada["headers"])
    assert r.status_code == 200 and r.json()["attempt"] == 1


def test_the_token_cache_expires_and_skips_a_lookup_older_than_a_change():
    now = [0.0]
    cache = TokenCache(ttl=10.0, clock=lambda: now[0])
    ada = Caller(id="a", name="Ada", email=None)
    cache.put("d1", ada, cache.generation)
    assert cache.get("d1") == ada
    now[0] = 11.0
    assert cache.get("d1") is None
    seen = cache.generation            # a lookup starts …
    cache.forget("a")                  # … the token changes meanwhile …
    cache.put("d1", ada, seen)         # … so what it read is not kept
    assert cache.get("d1") is None
    cache.put("d2", ada, cache.generation)
    cache.forget("a")
    assert cache.get("d2") is None


def test_no_token_cache_when_other_processes_share_the_database():
    def state(dialect: str) -> SimpleNamespace:
        return SimpleNamespace(db=SimpleNamespace(engine=SimpleNamespace(
            dialect=SimpleNamespace(name=dialect))))
    assert token_cache(state("postgresql")) is None
    assert isinstance(token_cache(state("sqlite")), TokenCache)


def test_a_failed_batch_of_visits_is_dropped_and_the_next_one_lands():
    written: list[list[dict]] = []

    class Recorder(VisitRecorder):
        fail = True

        def _write(self, rows: list[dict]) -> None:
            if self.fail:
                raise RuntimeError("disk full")
            written.append(rows)

    async def run() -> None:
        r = Recorder(engine=None, every=0.01)
        r.add("s1", 1)
        await r.flush()
        assert r.pending() == [] and written == []
        r.fail = False
        r.add("s1", 1)
        r.add("s1", 1)
        r.add("s2", 4)
        assert sorted(r.pending()) == [("s1", 1), ("s2", 4)]
        await asyncio.sleep(0.1)       # written by its own timer
        assert [(w["student_id"], w["chapter_id"]) for w in written[0]] == [("s1", 1), ("s2", 4)]
        r.add("s1", 1)                 # stored already: nothing to write
        assert r.pending() == []
    asyncio.run(run())


def test_visits_still_waiting_for_their_batch_are_written_when_the_server_stops(app_factory):
    """A visit is acknowledged before its batch is written; stopping the server writes the
    batch, so a restart finds it."""
    from fastapi.testclient import TestClient
    app = app_factory()
    with TestClient(app) as c:
        r = c.post("/api/students", json={"name": "Lin"})
        ada = r.json()
        visit_recorder(app.state).every = 3600.0        # the batch would wait an hour
        assert c.get("/api/chapters/4", headers={"Authorization": f"Bearer {ada['token']}"}
                     ).status_code == 200
        assert stored_visits(c, ada["id"]) == []
    with TestClient(app_factory()) as c:
        assert stored_visits(c, ada["id"]) == [4]
