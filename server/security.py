"""HTTP hardening as one pure ASGI middleware (SPEC §8): security headers on every response
and a cap on every request body, also one sent without a Content-Length (chunked).

Websocket scopes pass through untouched, except those of a direct socket route
(``direct_socket``): a route whose sockets a class opens by the hundred at once is answered
from here, before the exception middleware and the router — matching the path among every
route and solving the handler's parameters cost about a third of such a socket's start.

The Content-Security-Policy allows scripts from this origin only — no inline script, no
``eval`` — which every page of the app satisfies (each page loads its ES modules from
``/static/js``; ``/docs`` and ``/redoc`` are served the same way).
"""
from __future__ import annotations

import json
import re

from starlette._utils import get_route_path
from starlette.convertors import StringConvertor
from starlette.exceptions import HTTPException
from starlette.routing import compile_path
from starlette.types import ASGIApp, Message, Receive, Scope, Send

CSP = "; ".join([
    "default-src 'self'",
    "script-src 'self'",
    "style-src 'self' 'unsafe-inline'",     # style attributes set by widgets; never scripts
    "img-src 'self' data: blob:",
    "font-src 'self' data:",
    "connect-src 'self'",
    "worker-src 'self' blob:",
    "object-src 'none'",
    "base-uri 'self'",
    "form-action 'self'",
    "frame-ancestors 'self'",
])
HEADERS = [
    (b"x-content-type-options", b"nosniff"),
    (b"referrer-policy", b"same-origin"),
    (b"x-frame-options", b"SAMEORIGIN"),
    (b"cross-origin-opener-policy", b"same-origin"),
]


#: path prefix → (the route's path pattern, its ASGI app): see ``direct_socket``
_DIRECT: dict[str, tuple[re.Pattern, ASGIApp]] = {}


def direct_socket(path: str, app: ASGIApp) -> None:
    """Answer websocket scopes whose path matches ``path`` (a route path, e.g.
    ``/ws/sims/{sim_id}``, whose parameters come in ``scope["path_params"]`` as the router
    would put them) with ``app`` straight from ``SecurityMiddleware``. The app does its own
    validation; anything else it does not catch goes up as from the router."""
    prefix = path.split("{", 1)[0]
    regex, _, convertors = compile_path(path)
    if not all(isinstance(c, StringConvertor) for c in convertors.values()):
        raise ValueError(f"{path}: a direct socket's parameters are plain strings")
    _DIRECT[prefix] = (regex, app)


def too_large_detail(limit: int) -> str:
    return f"The request body is over {limit // 1024} KiB; send less."


class BodyTooLarge(HTTPException):
    """Raised from ``receive`` mid-body: an HTTPException, so FastAPI's body parsing passes it
    on to the app's handler (a 413 with its detail) instead of calling it a parse error."""

    def __init__(self, limit: int):
        super().__init__(413, too_large_detail(limit))


class SecurityMiddleware:
    """Adds the headers; answers 413 for a body over ``max_body`` bytes before (or while) it
    is read."""

    def __init__(self, app: ASGIApp, max_body: int = 1024 * 1024):
        self.app = app
        self.max_body = max_body

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            if scope["type"] == "websocket" and _DIRECT:
                path = get_route_path(scope)
                for prefix, (regex, app) in _DIRECT.items():
                    if path.startswith(prefix) and (match := regex.match(path)) is not None:
                        scope["path_params"] = match.groupdict()
                        await app(scope, receive, send)
                        return
            await self.app(scope, receive, send)
            return
        csp = CSP.encode()

        async def send_with_headers(message: Message) -> None:
            if message["type"] == "http.response.start":
                headers = [(k, v) for k, v in message.get("headers", [])
                           if k.lower() != b"content-security-policy"]
                headers.append((b"content-security-policy", csp))
                present = {k.lower() for k, _ in headers}
                headers.extend((k, v) for k, v in HEADERS if k not in present)
                message = {**message, "headers": headers}
            await send(message)

        length = _content_length(scope)
        if length is not None and length > self.max_body:
            await self._too_large(send_with_headers)
            return
        received = 0
        started = False

        async def capped_receive() -> Message:
            nonlocal received
            message = await receive()
            if message["type"] == "http.request":
                received += len(message.get("body", b""))
                if received > self.max_body:
                    raise BodyTooLarge(self.max_body)
            return message

        async def tracking_send(message: Message) -> None:
            nonlocal started
            if message["type"] == "http.response.start":
                started = True
            await send_with_headers(message)

        try:
            await self.app(scope, capped_receive, tracking_send)
        except BodyTooLarge:
            if not started:
                await self._too_large(send_with_headers)

    async def _too_large(self, send: Send) -> None:
        body = json.dumps({"detail": too_large_detail(self.max_body)}).encode()
        await send({"type": "http.response.start", "status": 413,
                    "headers": [(b"content-type", b"application/json"),
                                (b"content-length", str(len(body)).encode()),
                                (b"connection", b"close")]})
        await send({"type": "http.response.body", "body": body})


def _content_length(scope: Scope) -> int | None:
    for key, value in scope.get("headers", []):
        if key == b"content-length":
            try:
                return int(value)
            except ValueError:
                return None
    return None
