"""Server settings: one frozen object built by the CLI (or a test) and kept on ``app.state``."""
from __future__ import annotations

import os
from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field


class Settings(BaseModel):
    model_config = ConfigDict(frozen=True)

    data_dir: Path = Path("lecture-data")
    """holds lecture.db, models/ and instructor-token"""
    database_url: str | None = None
    """SQLAlchemy URL; default sqlite:///<data_dir>/lecture.db (WAL); postgresql+psycopg://…
    shares the state of several processes (SPEC §11)"""
    grading: Literal["local", "queue"] = "local"
    """local: grade in this process; queue: enqueue in the database for ``lecture grade-worker``"""
    node: str | None = None
    """this process's name behind a balancer (its 3-D scene keys start with it); default host-pid"""
    instructor_token: str | None = Field(default_factory=lambda: os.environ.get("LECTURE_INSTRUCTOR_TOKEN"))
    """from LECTURE_INSTRUCTOR_TOKEN; generated and written to <data_dir>/instructor-token when absent"""
    class_mode: bool = False
    """students need a join code or a roster link to register"""
    viser: bool = True
    """start the 3-D scene server (SPEC §9): Viser on 127.0.0.1, reached through /viser/<key>/"""
    dev_grader: bool = False
    """LOUD development switch: grade even when sandbox layers are missing"""
    rate_limit_per_minute: int = 30
    """lab submissions per student per minute"""
    grading_per_address: int = Field(default_factory=lambda: int(os.environ.get("LECTURE_GRADING_PER_ADDRESS", "300")))
    """lab submissions in flight per client address (from LECTURE_GRADING_PER_ADDRESS); a class
    behind one NAT address shares it, so the default fits 300 students (one each in flight)"""
    grading_address_seconds: float = Field(default_factory=lambda: float(os.environ.get("LECTURE_GRADING_ADDRESS_SECONDS", "6000")))
    """wall-clock seconds of grading per client address per minute (from
    LECTURE_GRADING_ADDRESS_SECONDS); default 300 students × their own 20 s"""
    forwarded_allow_ips: str | None = None
    """proxies trusted to set X-Forwarded-For (comma-separated addresses or networks, "*" for
    any); None: the peer's own address is the client's (``lecture serve --forwarded-allow-ips``)"""
    register_limit: str = Field(default_factory=lambda: os.environ.get("LECTURE_REGISTER_LIMIT", "300/minute"))
    """student creation per client address (a burst, refilled over the period; "0/minute" = off);
    from LECTURE_REGISTER_LIMIT. A whole class behind one NAT address shares it."""
    quiz_limit: str = Field(default_factory=lambda: os.environ.get("LECTURE_QUIZ_LIMIT", "60/minute"))
    """quiz answers per student; from LECTURE_QUIZ_LIMIT"""
    train_on_startup: bool = True
    """train missing sim models in the background at start-up"""
    models_dir: Path | None = None
    """trained-model cache; default <data_dir>/models"""
    start_grader: bool = True
    """start the sandbox zygote at start-up"""
    freeze_heap: bool = False
    """take start-up's objects and each loaded model out of the garbage collector's walk
    (``server.heap``); ``lecture serve`` turns it on — off where many apps share one process"""

    @property
    def models_path(self) -> Path:
        return self.models_dir or self.data_dir / "models"

    @property
    def db_url(self) -> str:
        return self.database_url or f"sqlite:///{self.data_dir / 'lecture.db'}"
