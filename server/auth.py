"""Identity: random bearer tokens, stored hashed, compared in constant time."""
from __future__ import annotations

import hashlib
import hmac
import secrets
from dataclasses import dataclass

from fastapi import Depends, HTTPException, Request
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from sqlalchemy import select
from sqlalchemy.orm import Session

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


def student_for_token(db: Session, token: str | None) -> Student | None:
    if not token or len(token) > 256:
        return None
    digest = hash_token(token)
    student = db.scalar(select(Student).where(Student.token_hash == digest))
    if student is None or not hmac.compare_digest(student.token_hash, digest):
        return None
    return student


def _token(creds: HTTPAuthorizationCredentials | None) -> str | None:
    return creds.credentials if creds else None


def optional_student(creds: HTTPAuthorizationCredentials | None = Depends(bearer),
                     db: Session = Depends(get_db)) -> Student | None:
    return student_for_token(db, _token(creds))


def current_student(creds: HTTPAuthorizationCredentials | None = Depends(bearer),
                    db: Session = Depends(get_db)) -> Student:
    if creds is None:
        raise HTTPException(401, "Sign in first: send 'Authorization: Bearer <token>' "
                                 "(POST /api/students gives you a token).",
                            headers={"WWW-Authenticate": "Bearer"})
    student = student_for_token(db, creds.credentials)
    if student is None:
        raise HTTPException(401, "That token is not valid. Create a student with "
                                 "POST /api/students or use the token you were given.",
                            headers={"WWW-Authenticate": "Bearer"})
    return student


def require_instructor(request: Request,
                       creds: HTTPAuthorizationCredentials | None = Depends(bearer),
                       db: Session = Depends(get_db)) -> None:
    """401 without a (valid) token; 403 for a student's token: it is valid, just not enough."""
    token = _token(creds)
    if is_instructor_token(request, token):
        return
    if student_for_token(db, token) is not None:
        raise HTTPException(403, "This is for the instructor only; a student's token cannot "
                                 "open it.")
    raise HTTPException(401, "This needs the instructor token (Authorization: Bearer ...; "
                             "see <data-dir>/instructor-token).",
                        headers={"WWW-Authenticate": "Bearer"})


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
    token = _token(creds)
    if is_instructor_token(request, token):
        return Principal(student=None, instructor=True)
    student = student_for_token(db, token)
    if student is None:
        raise HTTPException(401, "Send a student's or the instructor's token as "
                                 "'Authorization: Bearer <token>'.",
                            headers={"WWW-Authenticate": "Bearer"})
    return Principal(student=student, instructor=False)
