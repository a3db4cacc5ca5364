"""The app factory: settings in, a wired FastAPI app out. Only wiring lives here."""
from __future__ import annotations

import logging
import os
from contextlib import asynccontextmanager
from pathlib import Path

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from fastapi.staticfiles import StaticFiles
from sqlalchemy.exc import OperationalError
from starlette.exceptions import HTTPException as StarletteHTTPException

import sims
from sims.cache import ModelCache

from . import viser3d
from .db import Database
from .heap import freeze_long_lived
from .labs.store import storage_problem
from .queue import shared
from .routers import apidocs, chapters, health, instructor, labs, pages, quizzes, students
from .routers import sims as sims_router
from .ratelimit import MemoryRateLimiter
from .runtime import SimRuntime
from .security import SecurityMiddleware
from .settings import Settings

log = logging.getLogger("lecture")
ROOT = Path(__file__).resolve().parent.parent
STATIC_DIR = ROOT / "static"
#: any request body over this is refused with 413 before it is read (lab code has its own 64 KiB cap)
MAX_BODY_BYTES = 1024 * 1024



def instructor_token(settings: Settings) -> str:
    """The instructor token: from the environment, or the data dir, or freshly generated."""
    if settings.instructor_token:
        return settings.instructor_token
    path = settings.data_dir / "instructor-token"
    if path.exists():
        return path.read_text().strip()
    from .auth import new_token
    token = new_token()
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(token + "\n")
    print(f"Instructor token (saved to {path}): {token}", flush=True)
    return token


def join_code(settings: Settings) -> str:
    """The class join code (class mode): kept in <data-dir>/join-code, made on first start."""
    path = settings.data_dir / "join-code"
    if path.exists():
        return path.read_text().strip()
    import secrets
    code = "-".join(secrets.token_hex(2) for _ in range(3))  # short enough to read aloud
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(code + "\n")
    return code


def _start_grader(app: FastAPI, settings: Settings) -> None:
    app.state.grader = None
    if not settings.start_grader:
        app.state.grader_error = "the grader was not started (start_grader=False)"
        return
    try:
        from .grader import Limits
        from .labs.host import GradingHost
        from .labs.service import WORKERS
    except ImportError as e:
        app.state.grader_error = f"the grader is not installed: {e}"
        return
    # the sandboxed grader and the labs' trusted tests run in a grading process of their own
    # (a child, like the zygote): their numpy work never holds this process's GIL
    grader = GradingHost(limits=Limits(), dev_mode=settings.dev_grader, workers=WORKERS)
    grader.start()
    app.state.grader = grader


async def _flush_progress_marks(app: FastAPI) -> None:
    """Write the visits and run counts still waiting for their batch (at most a fraction of a
    second of them) before the server stops."""
    for name in ("visit_recorder", "run_recorder"):
        recorder = getattr(app.state, name, None)
        if recorder is not None:
            await recorder.flush()


def create_app(settings: Settings | None = None) -> FastAPI:
    settings = settings or Settings()

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        settings.data_dir.mkdir(parents=True, exist_ok=True)
        app.state.db.init()
        app.state.instructor_token = instructor_token(settings)
        if settings.class_mode:
            app.state.join_code = join_code(settings)
            print(f"Class mode: students join with the code {app.state.join_code} "
                  f"(or open /?join={app.state.join_code})", flush=True)
        _start_grader(app, settings)
        viser3d.start(app, settings)  # 3-D scenes (SPEC §9); off with --no-viser
        shared.setup(app, settings)   # PostgreSQL: limits, tokens, live panel, queue (SPEC §11)
        if settings.train_on_startup:
            app.state.runtime.ensure_all()  # in the background: start-up never waits
        if settings.freeze_heap:   # imports and the app: out of the collector's walk
            freeze_long_lived()
        yield
        await _flush_progress_marks(app)   # the last batch of visits and run counts
        shared.teardown(app)
        viser3d.stop(app)
        app.state.runtime.shutdown()
        if app.state.grader is not None:
            app.state.grader.stop()

    app = FastAPI(title="Imitation Learning, Part 2 — lecture server", version="1.0",
                  lifespan=lifespan, docs_url=None, redoc_url=None,  # served offline: apidocs
                  description="Chapters, quizzes, live simulations (WebSocket protocol v1 at "
                              "/ws/sims/{id}) and sandboxed code labs.")
    app.state.settings = settings
    app.state.db = Database(settings.db_url)
    app.state.runtime = SimRuntime(ModelCache(settings.models_path), sims.all_sims(),
                                   freeze_heap=settings.freeze_heap)
    app.state.live_sessions = {}
    app.state.grader = None
    app.state.instructor_token = settings.instructor_token
    app.state.join_code = None
    # per-process rate limits (SPEC §8); a multi-process server swaps in shared ones
    app.state.rate_limits = {"register": MemoryRateLimiter(settings.register_limit),
                             "quiz": MemoryRateLimiter(settings.quiz_limit)}

    @app.exception_handler(RequestValidationError)
    async def _validation(request: Request, exc: RequestValidationError) -> JSONResponse:
        first = exc.errors()[0] if exc.errors() else {}
        where = ".".join(str(p) for p in first.get("loc", ()) if p != "body")
        msg = first.get("msg", "invalid request")
        return JSONResponse({"detail": f"{where}: {msg}" if where else msg}, status_code=422)

    @app.exception_handler(StarletteHTTPException)
    async def _http(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        detail = exc.detail if isinstance(exc.detail, str) else str(exc.detail)
        if exc.status_code == 404 and detail == "Not Found":
            detail = f"Nothing at {request.url.path}; see /docs for the API."
        return JSONResponse({"detail": detail}, status_code=exc.status_code,
                            headers=getattr(exc, "headers", None))

    @app.exception_handler(OperationalError)
    async def _storage(request: Request, exc: OperationalError) -> JSONResponse:
        # the database locked past its timeout, or its disk full: the transaction rolled back
        log.warning("database unavailable for %s: %s", request.url.path, exc.orig)
        return JSONResponse({"detail": f"The server cannot store anything right now "
                                       f"({storage_problem(exc)}); nothing was changed. Try "
                                       f"again in a minute."},
                            status_code=503, headers={"Retry-After": "30"})

    # security headers on every response, and every request body capped (also chunked ones)
    app.add_middleware(SecurityMiddleware, max_body=MAX_BODY_BYTES)
    app.add_middleware(viser3d.PageSecurity)  # outermost: Viser's page gets its own CSP

    for module in (apidocs, health, chapters, quizzes, students, sims_router, labs, instructor,
                   viser3d, pages):
        app.include_router(module.router)
    app.mount("/static", StaticFiles(directory=STATIC_DIR), name="static")
    return app
