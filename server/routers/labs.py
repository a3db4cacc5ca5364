"""Code labs (SPEC §4, §7): list and read labs, submit code, read graded results.

Grading runs on the lab service's thread pool, never on the event loop; the result is stored
(committed) before the 201 goes out. The lab's reference and hidden tests never leave the
server: ``GET /api/labs/{id}`` shows only instructions and starter code.
"""
from __future__ import annotations

import asyncio
import threading

from fastapi import APIRouter, Depends, HTTPException, Request
from fastapi.responses import JSONResponse
from sqlalchemy import select
from sqlalchemy.orm import Session

from ..auth import Principal, current_student, current_student_or_instructor
from ..db import Student, Submission, get_db
from ..grader import SandboxUnavailable
from ..labs.driver import MAX_CODE_BYTES, new_id
from ..labs.models import LabDetail, LabResult, LabSummary, SubmissionIn
from ..labs.registry import Lab, registry
from ..labs.service import LabService, Refused

router = APIRouter(prefix="/api", tags=["labs"])

HISTORY_LIMIT = 100
_service_lock = threading.Lock()


def lab_service(request: Request) -> LabService:
    """The app's LabService (created on first use, sized from the settings)."""
    state = request.app.state
    service = getattr(state, "lab_service", None)
    if service is None:
        with _service_lock:
            service = getattr(state, "lab_service", None)
            if service is None:
                settings = getattr(state, "settings", None)
                service = LabService(getattr(settings, "rate_limit_per_minute", 30))
                state.lab_service = service
    return service


def _lab(lab_id: str) -> Lab:
    lab = registry().get(lab_id)
    if lab is None:
        known = ", ".join(l.id for l in registry().all())
        raise HTTPException(404, f"There is no lab called {lab_id!r}; the labs are {known}.")
    return lab


def _grader_or_503(request: Request):
    grader = getattr(request.app.state, "grader", None)
    if grader is None:
        reason = getattr(request.app.state, "grader_error", None) or "the grader is not running"
    else:
        status = grader.status()
        if status.get("available"):
            return grader
        reason = status.get("reason") or "the sandbox is not available"
    raise HTTPException(503, f"Grading is unavailable on this server ({reason}). Your code was "
                             f"not stored. Keep your draft and try again later; the host can "
                             f"see why at /healthz.")


@router.get("/labs", response_model=list[LabSummary])
def list_labs() -> list[dict]:
    """The three code labs, in chapter order."""
    return [lab.summary() for lab in sorted(registry().all(), key=lambda l: l.chapter)]


@router.get("/labs/{lab_id}", response_model=LabDetail)
def get_lab(lab_id: str) -> dict:
    """Instructions (Markdown) and starter code; never the reference or the hidden tests."""
    return _lab(lab_id).public()


@router.post("/labs/{lab_id}/submissions", status_code=201, response_model=LabResult,
             responses={403: {}, 413: {"description": "code over 64 KiB"},
                        429: {"description": "one in flight per student, rate limit, or queue full"},
                        503: {"description": "the sandboxed grader is unavailable"}})
async def submit(lab_id: str, body: SubmissionIn, request: Request,
                 student: Student = Depends(current_student),
                 auth_db: Session = Depends(get_db)) -> JSONResponse:
    """Grade ``code`` in the sandbox and return the result (stored before it is returned)."""
    # The token lookup's session (shared with current_student) would otherwise hold a pooled
    # connection for the whole grading; hand it back now. Storage opens its own session.
    student_id = student.id
    auth_db.close()
    lab = _lab(lab_id)
    size = len(body.code.encode("utf-8", "surrogatepass"))
    if size > MAX_CODE_BYTES:
        raise HTTPException(413, f"Your code is {size} bytes; a submission may be at most "
                                 f"{MAX_CODE_BYTES // 1024} KiB. Submit just the functions the "
                                 f"lab asks for.")
    grader = _grader_or_503(request)
    service = lab_service(request)
    try:
        admission = service.admit(student_id)
    except Refused as r:
        raise HTTPException(429, r.detail, headers={"Retry-After": str(r.retry_after)}) from None
    db = request.app.state.db
    submission_id = new_id()
    try:
        loop = asyncio.get_running_loop()
        result = await loop.run_in_executor(
            service.executor, _grade_and_store, service, db, lab, body.code, grader, student_id,
            submission_id)
    except SandboxUnavailable as e:
        raise HTTPException(503, f"Grading is unavailable on this server ({e}). Your code was "
                                 f"not stored; try again in a minute.") from None
    finally:
        admission.release()
    return JSONResponse(result, status_code=201)


def _grade_and_store(service: LabService, db, lab: Lab, code: str, grader, student_id: str,
                     submission_id: str) -> dict:
    """Runs on a grading thread: grade, then commit; only then may the 201 go out."""
    result = service.grade(lab, code, grader, student_id, submission_id)
    data = result.model_dump(mode="json")
    with db.session() as session:
        session.add(Submission(id=result.id, lab_id=lab.id, student_id=student_id, code=code,
                               status=result.status, score=result.score,
                               max_score=result.max_score, result=data,
                               created_at=result.created_at))
        session.commit()
    return data


def _stored(sub: Submission) -> dict:
    return dict(sub.result or {})


@router.get("/submissions/{submission_id}", response_model=LabResult,
            responses={403: {}, 404: {}})
def get_submission(submission_id: str, who: Principal = Depends(current_student_or_instructor),
                   db: Session = Depends(get_db)) -> JSONResponse:
    """One graded result, with its code; for its owner or the instructor."""
    sub = db.get(Submission, submission_id)
    if sub is None:
        raise HTTPException(404, f"There is no submission {submission_id!r}. Your own are "
                                 f"listed at GET /api/labs/{{lab_id}}/submissions.")
    if not who.instructor and (who.student is None or who.student.id != sub.student_id):
        raise HTTPException(403, "This submission belongs to another student; you can only "
                                 "read your own.")
    return JSONResponse({**_stored(sub), "code": sub.code})


@router.get("/labs/{lab_id}/submissions", response_model=list[LabResult])
def my_submissions(lab_id: str, student: Student = Depends(current_student),
                   db: Session = Depends(get_db)) -> JSONResponse:
    """The caller's own results for this lab, newest first (without the code)."""
    _lab(lab_id)
    subs = db.scalars(select(Submission)
                      .where(Submission.lab_id == lab_id, Submission.student_id == student.id)
                      .order_by(Submission.created_at.desc()).limit(HISTORY_LIMIT))
    return JSONResponse([_stored(s) for s in subs])
