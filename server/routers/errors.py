"""The error replies the API documents: every refusal is ``{"detail": "<what to do>"}``
(the app's handlers make it so, also for validation errors), declared per status code with
``responses=errors(404, 422, ...)`` on a router or a route."""
from __future__ import annotations

from pydantic import BaseModel

WHY = {
    401: "no token, or one that is not valid",
    403: "a valid token that may not do this",
    404: "no such item",
    409: "in conflict with work already running",
    413: "the request (or the code in it) is too large",
    415: "a body of the wrong media type",
    422: "the request is malformed: which field and why",
    429: "too many requests: wait Retry-After seconds",
    503: "a service it needs is unavailable for now",
}


class ErrorOut(BaseModel):
    """Every error reply: a sentence saying what went wrong and what to do."""
    detail: str


def errors(*codes: int, **described: str) -> dict:
    """``responses=`` entries for these status codes (``described``: ``_404="..."`` to say
    more than the default)."""
    return {code: {"model": ErrorOut, "description": described.get(f"_{code}", WHY[code])}
            for code in codes}
