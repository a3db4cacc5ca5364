"""Storing graded results: one writer thread, group commits.

SQLite takes one writer at a time and, at ``synchronous=FULL``, an fsync per commit: one
commit per result caps grading at the disk's fsyncs a second (≈ 30/s on a busy disk),
whatever the CPUs can grade. Here grading threads hand their rows to one writer, which
commits whatever has gathered in one transaction — one fsync for all of them — and only then
resolves each row's Future, so a 201 still goes out only once its result is on disk.

A failed commit (the database locked past its timeout, the disk full) rolls back, so nothing
is half-written; the rows of that batch are retried one by one, so one bad row cannot fail
its neighbours, and each Future gets its own outcome (the router answers 503 on failure).

The writer keeps one connection of its own for as long as it runs and inserts through the
table (SQLAlchemy Core, one ``executemany`` per batch), not through ORM sessions: opening a
SQLite connection per commit costs its PRAGMAs, and closing the last connection to a WAL
database checkpoints and truncates the log (an fsync) every time; even a pooled checkout per
batch costs a pool round and its events. A connection that failed is discarded and a new
one opened for the next batch.
"""
from __future__ import annotations

import logging
import queue
import threading
from collections import defaultdict
from concurrent.futures import Future
from typing import Any

log = logging.getLogger(__name__)

#: rows committed together at most (one transaction)
BATCH = 64
#: how long a commit waits for a database locked by someone else before it fails (SQLite)
BUSY_SECONDS = 5.0


def storage_problem(exc: BaseException) -> str:
    """A database failure in words a student (and the host) can act on."""
    text = str(getattr(exc, "orig", None) or exc).lower()
    if "locked" in text or "busy" in text:
        return "the database is busy (locked by another program)"
    if "full" in text or "no space" in text or "disk i/o" in text or "quota" in text:
        return "the server's disk is full"
    return "the database failed"


class ResultWriter:
    def __init__(self, db: Any, model: Any, batch: int = BATCH):
        self.db = db
        self.model = model
        self.table = model.__table__  # a mapped class's table
        # one statement for every batch: built afresh, its cache key (≈ 40 µs) would be
        # worked out again for each
        self._insert = self.table.insert()
        self.batch = max(1, int(batch))
        self.busy_seconds = BUSY_SECONDS
        self._queue: queue.SimpleQueue = queue.SimpleQueue()
        self._thread: threading.Thread | None = None
        self._lock = threading.Lock()
        self._conn: Any = None          # the writer thread's own connection
        self._busy_applied: float | None = None
        self.commits = 0
        """transactions committed (a figure for benchmarks and tests)"""

    def store(self, **row: Any) -> Future:
        """Queue one row; its Future resolves (None) once committed, or raises what failed."""
        future: Future = Future()
        with self._lock:
            if self._thread is None or not self._thread.is_alive():
                self._thread = threading.Thread(target=self._run, name="result-writer", daemon=True)
                self._thread.start()
        self._queue.put((row, future))
        return future

    def _run(self) -> None:
        while True:
            items = [self._queue.get()]
            while len(items) < self.batch:
                try:
                    items.append(self._queue.get_nowait())
                except queue.Empty:
                    break
            try:
                self._commit([row for row, _ in items])
            except Exception as e:  # noqa: BLE001 - each row gets its own verdict below
                if len(items) == 1:
                    items[0][1].set_exception(e)
                    continue
                for row, future in items:
                    try:
                        self._commit([row])
                    except Exception as one:  # noqa: BLE001 - handed to the waiting request
                        future.set_exception(one)
                    else:
                        future.set_result(None)
                continue
            for _, future in items:
                future.set_result(None)

    def _connection(self) -> Any:
        if self._conn is None:
            self._conn = self.db.engine.connect()
            self._busy_applied = None
        if self._conn.dialect.name == "sqlite" and self._busy_applied != self.busy_seconds:
            # a locked database answers within busy_seconds, not the engine's 30 s
            self._conn.exec_driver_sql(f"PRAGMA busy_timeout={int(self.busy_seconds * 1000)}")
            self._conn.commit()
            self._busy_applied = self.busy_seconds
        return self._conn

    def _commit(self, rows: list[dict]) -> None:
        by_keys: defaultdict[tuple, list[dict]] = defaultdict(list)
        for row in rows:      # one executemany per shape of row (they share one shape here)
            by_keys[tuple(sorted(row))].append(row)
        conn = self._connection()
        try:
            for same in by_keys.values():
                conn.execute(self._insert, same)
            conn.commit()
        except BaseException:
            try:
                conn.rollback()          # nothing of this batch is kept
            except Exception:  # noqa: BLE001 - the connection is dropped below
                pass
            self._drop_connection()
            raise
        self.commits += 1

    def _drop_connection(self) -> None:
        """After a failure: the connection is discarded, never handed back to the pool (it
        may be broken, and it carries this writer's busy timeout)."""
        conn, self._conn = self._conn, None
        if conn is not None:
            try:
                conn.invalidate()
                conn.close()
            except Exception:  # noqa: BLE001 - a broken connection may fail to close
                pass
