"""Identity: random bearer tokens, stored hashed, compared in constant time."""
from __future__ import annotations

import hashlib
import hmac
import secrets
import threading
import time
from dataclasses import dataclass
from typing import Callable

from fastapi import Depends, HTTPException, Request
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from sqlalchemy import Connection, bindparam, select
from sqlalchemy.orm import Session
from starlette.concurrency import run_in_threadpool

from .db import Student, get_db

bearer = HTTPBearer(auto_error=False, description="a student's or the instructor's token")


def new_token() -> str:
    """256 random bits, URL-safe."""
    return secrets.token_urlsafe(32)


def hash_token(token: str) -> str:
    # tokens carry 256 bits of entropy, so a fast hash is enough (no dictionary to attack)
    return hashlib.sha256(token.encode()).hexdigest()


def is_instructor_token(request: Request, token: str | None) -> bool:
    expected = request.app.state.instructor_token
    if not token or not expected:
        return False
    return hmac.compare_digest(token.encode(), expected.encode())


NO_TOKEN = ("Sign in first: send 'Authorization: Bearer <token>' "
            "(POST /api/students gives you a token).")
BAD_TOKEN = ("That token is not valid. Create a student with "
             "POST /api/students or use the token you were given.")


def student_for_token(db: Session, token: str | None) -> Student | None:
    if not token or len(token) > 256:
        return None
    digest = hash_token(token)
    student = db.scalar(select(Student).where(Student.token_hash == digest))
    if student is None or not hmac.compare_digest(student.token_hash, digest):
        return None
    return student


def token_of(creds: HTTPAuthorizationCredentials | None) -> str | None:
    return creds.credentials if creds else None


def optional_student(creds: HTTPAuthorizationCredentials | None = Depends(bearer),
                     db: Session = Depends(get_db)) -> Student | None:
    return student_for_token(db, token_of(creds))


def current_student(creds: HTTPAuthorizationCredentials | None = Depends(bearer),
                    db: Session = Depends(get_db)) -> Student:
    if creds is None:
        raise HTTPException(401, NO_TOKEN, headers={"WWW-Authenticate": "Bearer"})
    student = student_for_token(db, creds.credentials)
    if student is None:
        raise HTTPException(401, BAD_TOKEN, headers={"WWW-Authenticate": "Bearer"})
    return student


async def require_instructor(request: Request,
                             creds: HTTPAuthorizationCredentials | None = Depends(bearer)) -> None:
    """401 without a (valid) token; 403 for a student's token: it is valid, just not enough.
    The instructor's own token is checked on the event loop (no database, no thread)."""
    token = token_of(creds)
    if is_instructor_token(request, token):
        return
    is_student = bool(token) and await run_in_threadpool(_is_student_token, request, token)
    if is_student:
        raise HTTPException(403, "This is for the instructor only; a student's token cannot "
                                 "open it.")
    raise HTTPException(401, "This needs the instructor token (Authorization: Bearer ...; "
                             "see <data-dir>/instructor-token).",
                        headers={"WWW-Authenticate": "Bearer"})


async def caller_or_401(request: Request, token: str | None) -> Caller:
    """:func:`require_caller` from the cache on the event loop, else on a worker thread."""
    caller = cached_caller(request, token)
    return caller if caller is not None else await run_in_threadpool(_require, request, token)


def _require(request: Request, token: str | None) -> Caller:
    with request.app.state.db.engine.connect() as conn:
        return require_caller(request, conn, token)


def _is_student_token(request: Request, token: str | None) -> bool:
    with request.app.state.db.engine.connect() as conn:
        return signed_in(request, conn, token) is not None


# ---- the callers of the hot endpoints: plain rows, a cache, one thread hop ---------------------

@dataclass(frozen=True)
class Caller:
    """A signed-in student as the hot endpoints need them: identity only (no ORM object)."""
    id: str
    name: str
    email: str | None


_BY_DIGEST = select(Student.id, Student.name, Student.email, Student.token_hash) \
    .where(Student.token_hash == bindparam("digest"))


class TokenCache:
    """token digest → :class:`Caller`, each kept ``ttl`` seconds (at most ``size`` of them).

    Only for a database this process alone writes (SQLite): a token or a name changes only
    through this process's endpoints, which call :meth:`forget`, so a cached answer is never
    stale. With a database several processes share (PostgreSQL, SPEC §11) another process may
    replace a token, so there :func:`token_cache` gives no cache and every request looks up."""

    def __init__(self, ttl: float = 60.0, size: int = 50_000,
                 clock: Callable[[], float] = time.monotonic):
        self.ttl, self.size, self.clock = ttl, size, clock
        self._entries: dict[str, tuple[Caller, float]] = {}
        self._lock = threading.Lock()
        #: counts :meth:`forget` calls: a lookup that began before one is not cached
        self.generation = 0

    def get(self, digest: str) -> Caller | None:
        hit = self._entries.get(digest)
        if hit is None or hit[1] < self.clock():
            return None
        return hit[0]

    def put(self, digest: str, caller: Caller, generation: int) -> None:
        """Keep ``caller``, looked up after :attr:`generation` was ``generation``."""
        with self._lock:
            if generation != self.generation:   # a token or name changed meanwhile
                return
            if len(self._entries) >= self.size:
                now = self.clock()
                self._entries = {d: e for d, e in self._entries.items() if e[1] >= now}
                if len(self._entries) >= self.size:
                    self._entries.clear()
            self._entries[digest] = (caller, self.clock() + self.ttl)

    def forget(self, student_id: str) -> None:
        """Drop every entry of this student (their token or name changed)."""
        with self._lock:
            self.generation += 1
            self._entries = {d: e for d, e in self._entries.items() if e[0].id != student_id}


def token_cache(state) -> TokenCache | None:  # noqa: ANN001 - the app's state
    """The app's token cache (``app.state.token_cache``, made on first use); None when the
    database is shared with other processes."""
    if not hasattr(state, "token_cache"):
        sqlite = state.db.engine.dialect.name == "sqlite"
        state.token_cache = TokenCache() if sqlite else None
    cache: TokenCache | None = state.token_cache
    return cache


def forget_student(request: Request, student_id: str) -> None:
    """Call after a student's token or name changed."""
    cache = token_cache(request.app.state)
    if cache is not None:
        cache.forget(student_id)


def cached_caller(request: Request, token: str | None) -> Caller | None:
    """The caller from the cache alone (no I/O: fine on the event loop); None when unknown."""
    cache = token_cache(request.app.state)
    if cache is None or not token or len(token) > 256:
        return None
    return cache.get(hash_token(token))


def signed_in(request: Request, conn: Connection, token: str | None) -> Caller | None:
    """The student ``token`` belongs to (cache, else one indexed statement), or None."""
    if not token or len(token) > 256:
        return None
    digest = hash_token(token)
    cache = token_cache(request.app.state)
    caller = cache.get(digest) if cache is not None else None
    if caller is not None:
        return caller
    generation = cache.generation if cache is not None else 0
    row = conn.execute(_BY_DIGEST, {"digest": digest}).first()
    if row is None or not hmac.compare_digest(row.token_hash, digest):
        return None
    caller = Caller(id=row.id, name=row.name, email=row.email)
    if cache is not None:
        cache.put(digest, caller, generation)
    return caller


def require_caller(request: Request, conn: Connection, token: str | None) -> Caller:
    """:func:`signed_in`, or the 401 of :func:`current_student`."""
    if token is None:
        raise HTTPException(401, NO_TOKEN, headers={"WWW-Authenticate": "Bearer"})
    caller = signed_in(request, conn, token)
    if caller is None:
        raise HTTPException(401, BAD_TOKEN, headers={"WWW-Authenticate": "Bearer"})
    return caller


def rate_limited(name: str, key: str, request: Request, what: str) -> None:
    """Spend one request of the app's limit ``name`` for ``key``; 429 with Retry-After."""
    from .ratelimit import retry_after
    limiter = request.app.state.rate_limits.get(name)
    wait = limiter.hit(key) if limiter is not None else None
    if wait is not None:
        after = retry_after(wait)
        raise HTTPException(429, f"Too many {what}; wait {after} s and try again.",
                            headers={"Retry-After": after})


@dataclass(frozen=True)
class Principal:
    """Who is calling: a student, the instructor, or both unknown (never both set)."""
    student: Student | None
    instructor: bool


def current_student_or_instructor(request: Request,
                                  creds: HTTPAuthorizationCredentials | None = Depends(bearer),
                                  db: Session = Depends(get_db)) -> Principal:
    token = token_of(creds)
    if is_instructor_token(request, token):
        return Principal(student=None, instructor=True)
    student = student_for_token(db, token)
    if student is None:
        raise HTTPException(401, "Send a student's or the instructor's token as "
                                 "'Authorization: Bearer <token>'.",
                            headers={"WWW-Authenticate": "Bearer"})
    return Principal(student=student, instructor=False)


async def rate_limited_async(name: str, key: str, request: Request, what: str) -> None:
    """:func:`rate_limited` on the event loop when the limiter keeps its buckets in memory,
    else on a worker thread (a limiter shared through the database does I/O)."""
    limiter = request.app.state.rate_limits.get(name)
    if getattr(limiter, "in_memory", False):
        rate_limited(name, key, request, what)
    else:
        await run_in_threadpool(rate_limited, name, key, request, what)
