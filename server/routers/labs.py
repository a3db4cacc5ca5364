"""Code labs (SPEC §4, §7): list and read labs, submit code, read graded results.

Grading runs on the lab service's grading threads (fairly queued across clients), never on
the event loop; with the app's grader they hand the submission to the grading process
(:mod:`server.labs.host`), where the hidden tests run; the result is stored (committed) before the 201 goes out. The lab's reference
and hidden tests never leave the server: ``GET /api/labs/{id}`` shows only instructions and
starter code. The grader, the lab service and the registry come in through ``Depends``
(:func:`get_grader`, :func:`get_lab_service`, :func:`get_registry`), so tests can override them.
"""
from __future__ import annotations

import asyncio
import json
import secrets
import threading
import weakref
from concurrent.futures import Future

from fastapi import APIRouter, Depends, HTTPException, Request, Response
from fastapi.security import HTTPAuthorizationCredentials
from starlette.concurrency import run_in_threadpool
from sqlalchemy import select
from sqlalchemy.exc import SQLAlchemyError
from sqlalchemy.orm import Session

from ..auth import (Principal, bearer, caller_or_401, current_student,
                    current_student_or_instructor, token_of)
from ..db import Student, Submission, get_db
from ..grader import SandboxUnavailable
from ..grader.limits import CodeProblem
from ..labs.driver import Runner, limits_of, new_id
from ..labs.models import Graded, LabDetail, LabResult, LabSummary, SubmissionDetail, SubmissionIn
from ..labs.registry import Lab, Registry, loaded_registry, registry
from ..labs.store import ResultWriter, storage_problem
from .errors import errors
from ..labs.service import ADDRESS_SECONDS_PER_MINUTE, PER_ADDRESS, LabService, Refused

router = APIRouter(prefix="/api", tags=["labs"], responses=errors(422))

HISTORY_LIMIT = 100
_service_lock = threading.Lock()


async def get_registry() -> Registry:
    """The labs on disk (async: a sync dependency would cost a worker-thread hop; the first
    call loads them on a worker thread, off the event loop)."""
    loaded = loaded_registry()
    return loaded if loaded is not None else await run_in_threadpool(registry)


def lab_service_of(app) -> LabService:
    """The app's LabService (created on first use, sized from the settings)."""
    state = app.state
    service = getattr(state, "lab_service", None)
    if service is None:
        with _service_lock:
            service = getattr(state, "lab_service", None)
            if service is None:
                settings = getattr(state, "settings", None)
                service = LabService(
                    getattr(settings, "rate_limit_per_minute", 30),
                    per_address=getattr(settings, "grading_per_address", PER_ADDRESS),
                    address_seconds=getattr(settings, "grading_address_seconds",
                                            ADDRESS_SECONDS_PER_MINUTE))
                state.lab_service = service
    return service


async def get_lab_service(request: Request) -> LabService:
    """The app's LabService (async: a sync dependency would cost a worker-thread hop)."""
    return lab_service_of(request.app)


async def get_grader(request: Request) -> Runner | None:
    """The app's sandboxed grader (None when it was not started); availability is checked
    per submission, after the request itself has been validated."""
    return getattr(request.app.state, "grader", None)


#: kept for callers of the old name
lab_service = get_lab_service


def _lab(labs: Registry, lab_id: str) -> Lab:
    lab = labs.get(lab_id)
    if lab is None:
        known = ", ".join(l.id for l in labs.all())
        raise HTTPException(404, f"There is no lab called {lab_id!r}; the labs are {known}.")
    return lab


def _available_or_503(request: Request, grader: Runner | None) -> Runner:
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
def list_labs(labs: Registry = Depends(get_registry)) -> list[LabSummary]:
    """The three code labs, in chapter order."""
    return [LabSummary(**lab.summary()) for lab in sorted(labs.all(), key=lambda l: l.chapter)]


@router.get("/labs/{lab_id}", response_model=LabDetail, responses=errors(404))
def get_lab(lab_id: str, labs: Registry = Depends(get_registry)) -> LabDetail:
    """Instructions (Markdown) and starter code; never the reference or the hidden tests."""
    return LabDetail(**_lab(labs, lab_id).public())


@router.post("/labs/{lab_id}/submissions", status_code=201, response_model=LabResult,
             responses=errors(401, 403, 404, 413, 422, 429, 503,
                              _413="code over the grader's size limit",
                              _422="code that is not valid UTF-8 text, or a malformed body",
                              _429="in flight already, a rate or grading-time limit, or the "
                                   "queue is full",
                              _503="the sandboxed grader or the database is unavailable"))
async def submit(lab_id: str, body: SubmissionIn, request: Request,
                 creds: HTTPAuthorizationCredentials | None = Depends(bearer),
                 labs: Registry = Depends(get_registry),
                 grader: Runner | None = Depends(get_grader),
                 service: LabService = Depends(get_lab_service)) -> LabResult:
    """Grade ``code`` in the sandbox and return the result (stored before it is returned)."""
    # the caller from the token cache on the event loop (else one statement on a worker
    # thread): no ORM session, no pooled connection held, no thread hop once cached
    student_id = (await caller_or_401(request, token_of(creds))).id
    lab = _lab(labs, lab_id)
    try:
        limits_of(grader).check_code(body.code)
    except CodeProblem as e:
        raise HTTPException(413 if e.too_large else 422,
                            e.message[0].upper() + e.message[1:]) from None
    queue = getattr(request.app.state, "grading_queue", None)
    if queue is not None:     # --grading queue (SPEC §11): stored, enqueued, graded by a worker
        return await queue.submit(request, lab, body.code, student_id)
    grader = _available_or_503(request, grader)
    address = request.client.host if request.client else "unknown"
    try:
        admission = service.admit(student_id, address)
    except Refused as r:
        raise HTTPException(429, r.detail, headers={"Retry-After": str(r.retry_after)}) from None
    db = request.app.state.db
    try:
        future = service.submit(admission, _grade_then_store, service, db, lab, body.code,
                                grader, student_id, new_id())
    except BaseException:
        service.cancel(admission)
        raise
    try:
        graded, stored = await asyncio.wrap_future(future)
        if stored is not None:   # the 201 goes out only once the result is on disk
            await asyncio.wrap_future(stored)
        # serialised by the grading process: the event loop only sends the bytes
        return Response(graded.body, status_code=201, media_type="application/json")  # type: ignore[return-value]
    except SandboxUnavailable as e:
        raise HTTPException(503, f"Grading is unavailable on this server ({e}). Your code was "
                                 f"not stored; try again in a minute.") from None
    except Refused as r:       # it waited past the queue's bound and was not run
        raise HTTPException(429, r.detail, headers={"Retry-After": str(r.retry_after)}) from None
    except SQLAlchemyError as e:
        raise HTTPException(503, f"Your code was graded but its result could not be stored "
                                 f"({storage_problem(e)}), so nothing was kept. Keep your draft "
                                 f"and submit again in a minute.") from None
    finally:
        admission.release()


_writers: "weakref.WeakKeyDictionary[object, ResultWriter]" = weakref.WeakKeyDictionary()


def result_writer(db) -> ResultWriter:
    """The database's one result writer (group commits; see :mod:`server.labs.store`)."""
    with _service_lock:
        writer = _writers.get(db)
        if writer is None:
            writer = _writers[db] = ResultWriter(db, Submission)
        return writer


def _grade_then_store(service: LabService, db, lab: Lab, code: str, grader, student_id: str,
                      submission_id: str) -> tuple[Graded, Future | None]:
    """Runs on a grading thread: grade, then hand the row to the writer (the thread goes on
    to the next submission while it commits). Returns the result (its ``body``, the 201's, as
    the grading process encoded it) and the commit's Future; code refused before running
    (status "rejected") is answered but not stored (None)."""
    seed = secrets.randbits(63)   # the hidden inputs' seed, kept so a regrade draws the same
    graded = service.grade_json(lab, code, grader, student_id, submission_id, seed=seed)
    if graded.status == "rejected":
        return graded, None
    stored = result_writer(db).store(
        id=submission_id, lab_id=lab.id, student_id=student_id, code=code,
        status=graded.status, score=graded.score, max_score=graded.max_score,
        result=json.loads(graded.body), created_at=graded.created_at, grading_seed=seed)
    return graded, stored


def _grade_and_store(service: LabService, db, lab: Lab, code: str, grader, student_id: str,
                     submission_id: str) -> LabResult:
    """Grade, then wait until the result is committed."""
    graded, stored = _grade_then_store(service, db, lab, code, grader, student_id,
                                       submission_id)
    if stored is not None:
        stored.result()
    return graded.result()


@router.get("/submissions/{submission_id}", response_model=SubmissionDetail,
            responses=errors(401, 403, 404))
def get_submission(submission_id: str, who: Principal = Depends(current_student_or_instructor),
                   db: Session = Depends(get_db)) -> SubmissionDetail:
    """One graded result, with its code; for its owner or the instructor."""
    sub = db.get(Submission, submission_id)
    if sub is None:
        raise HTTPException(404, f"There is no submission {submission_id!r}. Your own are "
                                 f"listed at GET /api/labs/{{lab_id}}/submissions.")
    if not who.instructor and (who.student is None or who.student.id != sub.student_id):
        raise HTTPException(403, "This submission belongs to another student; you can only "
                                 "read your own.")
    return SubmissionDetail(**dict(sub.result or {}), code=sub.code)


@router.get("/labs/{lab_id}/submissions", response_model=list[LabResult],
            responses=errors(401, 404))
def my_submissions(lab_id: str, student: Student = Depends(current_student),
                   db: Session = Depends(get_db),
                   labs: Registry = Depends(get_registry)) -> list[LabResult]:
    """The caller's own results for this lab, newest first (without the code)."""
    _lab(labs, lab_id)
    subs = db.scalars(select(Submission)
                      .where(Submission.lab_id == lab_id, Submission.student_id == student.id)
                      .order_by(Submission.created_at.desc()).limit(HISTORY_LIMIT))
    return [LabResult(**dict(s.result or {})) for s in subs]
