"""The lab result (SPEC §7) — what the API returns, the database stores and the CLI prints."""
from __future__ import annotations

from dataclasses import dataclass
from datetime import datetime
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field

Status = Literal["graded", "error", "rejected"]
Visibility = Literal["visible", "hidden", "after_due_date", "after_published"]


class TestResult(BaseModel):
    name: str
    score: float
    max_score: float
    output: str
    """the feedback: what was checked, and what went wrong in words"""
    visibility: Visibility = "visible"


class LabResult(BaseModel):
    model_config = ConfigDict(extra="forbid")

    id: str
    lab_id: str
    student_id: str
    status: Status
    """graded: the tests ran (any score) · error: the code could not be run (e.g. a syntax
    error), so no test could award points · rejected: refused before running (e.g. too large)"""
    score: float
    max_score: float
    tests: list[TestResult]
    execution_time: float
    """seconds spent grading (sandbox start-up, the student's calls and the parent's checks)"""
    created_at: datetime
    outcome: dict[str, Any] | None = None
    """data for the result panel's plot (e.g. the DAgger drift per round)"""
    message: str | None = None
    """a one-line summary for status error/rejected"""


@dataclass(frozen=True)
class Graded:
    """A graded result as the grading process sent it: its JSON (the 201's body and the
    stored row, as they are) and the few fields the row needs beside it, so the web process
    neither validates nor re-encodes what the grading process built and encoded."""
    body: bytes
    status: Status
    score: float
    max_score: float
    created_at: datetime

    @classmethod
    def of(cls, result: "LabResult") -> "Graded":
        return cls(result.model_dump_json().encode(), result.status, result.score,
                   result.max_score, result.created_at)

    def result(self) -> "LabResult":
        return LabResult.model_validate_json(self.body)


class SubmissionIn(BaseModel):
    model_config = ConfigDict(extra="forbid")

    code: str = Field(description="the whole Python source of the submission (≤ 64 KiB)")


class LabSummary(BaseModel):
    id: str
    title: str
    chapter: int
    max_score: float


class LabDetail(LabSummary):
    instructions: str
    """Markdown"""
    starter_code: str
    functions: list[str]


class SubmissionDetail(LabResult):
    """One stored result with the code it graded (for its owner or the instructor)."""

    code: str
