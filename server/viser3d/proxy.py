"""``/viser/<key>/``: Viser's page and websocket, through the main app, for key holders only.

Viser listens on 127.0.0.1 only and checks nothing itself (no auth, no Origin). This router
is the door: the page is served for a live key only; the websocket (which Viser's client
derives from the page address: ``ws(s)://<host>/viser/<key>``) must carry a live key and come
from this app's own origin, and is then spliced to Viser (in the scene process, at the room's
internal id: the key itself never leaves this process) with its ``viser-v<version>``
subprotocol passed through. Client messages that ask for a public share link are dropped
here (Viser's own handler is disabled too). When the key dies the spliced sockets close.
"""
from __future__ import annotations

import asyncio
import gzip
import logging
from functools import lru_cache
from pathlib import Path
from urllib.parse import urlsplit

import msgspec
from fastapi import APIRouter, Request, WebSocket
from fastapi.responses import JSONResponse, RedirectResponse, Response
from starlette.websockets import WebSocketDisconnect, WebSocketState

from .hub import ViserHub
from .splice import TRANSPORT, Upstream, page_transport

log = logging.getLogger("lecture.viser")
router = APIRouter(tags=["3-D scenes"])

#: client messages never forwarded: each would make Viser open a public tunnel (or close one)
BLOCKED_MESSAGES = frozenset({"ShareUrlRequest", "ShareUrlDisconnect"})
#: the largest message a page may send (camera and GUI updates are a few hundred bytes)
MAX_CLIENT_MESSAGE = 256 * 1024
#: the close code of a refused handshake (before accept: the page gets HTTP 403)
_POLICY = 1008

#: headers on the page: it carries the key in its address, so it must not leak or be framed
PAGE_HEADERS = {
    "Cache-Control": "no-store",
    "Referrer-Policy": "no-referrer",
    "X-Frame-Options": "SAMEORIGIN",
    "X-Content-Type-Options": "nosniff",
}


#: the page's Content-Security-Policy. Viser's single-file client unpacks itself: a zstd
#: decoder in WebAssembly inflates the bundle, which then runs as an inline module script, so
#: this one page (vendor code only, nothing a user wrote) needs inline scripts, WebAssembly,
#: string evaluation, and scripts and workers from data: URLs (without these its 3-D labels
#: silently vanish);
#: everything else stays as strict as the app's own pages.
PAGE_CSP = "; ".join([  # noqa: FLY002 — one directive a line
    "default-src 'self'",
    "script-src 'self' 'unsafe-inline' 'unsafe-eval' 'wasm-unsafe-eval' blob: data:",
    "style-src 'self' 'unsafe-inline'",
    "img-src 'self' data: blob:",
    "font-src 'self' data:",
    "connect-src 'self' data: blob:",
    "worker-src 'self' blob: data:",
    "object-src 'none'",
    "base-uri 'none'",
    "form-action 'none'",
    "frame-ancestors 'self'",
])


class PageSecurity:
    """ASGI middleware, outermost: gives ``/viser/<key>/`` pages ``PAGE_CSP`` in place of the
    app-wide policy (which forbids the inline script Viser's client is made of), and leaves a
    ``/viser/<key>`` websocket's transport in its scope for the splice (``splice.py``)."""

    def __init__(self, app):
        self.app = app

    async def __call__(self, scope, receive, send) -> None:
        path = scope.get("path", "")
        if scope["type"] == "websocket" and path.startswith("/viser/"):
            transport = page_transport(send)
            if transport is not None:
                scope = {**scope, TRANSPORT: transport}
        if scope["type"] != "http" or not (path.startswith("/viser/") and path.endswith("/")
                                           and path.count("/") == 3):
            await self.app(scope, receive, send)
            return

        async def send_with_csp(message) -> None:
            if message["type"] == "http.response.start":
                headers = [(k, v) for k, v in message.get("headers", [])
                           if k.lower() != b"content-security-policy"]
                headers.append((b"content-security-policy", PAGE_CSP.encode()))
                message = {**message, "headers": headers}
            await send(message)
        await self.app(scope, receive, send_with_csp)


@lru_cache(maxsize=1)
def _page() -> tuple[bytes, bytes]:
    """Viser's prebuilt single-file client, as it ships in the wheel (plain and gzipped)."""
    import viser
    raw = (Path(viser.__file__).parent / "client" / "build" / "index.html").read_bytes()
    return raw, gzip.compress(raw, 6)


def _hub(app) -> ViserHub | None:
    """The app's hub while it offers 3-D views (not once it gave its scene process up)."""
    hub = getattr(app.state, "viser", None)
    return hub if hub is not None and hub.running else None


def _off_reason(app) -> str:
    hub = getattr(app.state, "viser", None)
    return (getattr(hub, "failure", None) or getattr(app.state, "viser_off_reason", None)
            or "The 3-D view is off on this server (it was started with --no-viser).")


def _no_key() -> JSONResponse:
    return JSONResponse({"detail": "No 3-D scene has this address: it belongs to a session that "
                                   "has ended, or it was mistyped. Press “View in 3-D” beside "
                                   "the simulation again for a fresh one."}, status_code=404)


def same_origin(origin: str | None, host: str | None) -> bool:
    """True when a browser's ``Origin`` names this very host (scheme http or https)."""
    if not origin or not host:
        return False
    parts = urlsplit(origin)
    return parts.scheme in ("http", "https") and parts.netloc.lower() == host.lower()


@router.get("/api/view3d")
async def view3d_status(request: Request) -> dict:
    """Whether this server offers 3-D views (SPEC §9), and if not, why. A view itself is asked
    for over the sim's socket: the command ``view3d`` answers with its private address."""
    from .scenes import VIEWS
    hub = _hub(request.app)
    return {"available": hub is not None, "reason": None if hub is not None else _off_reason(request.app),
            "sims": sorted(VIEWS)}


@router.get("/viser", include_in_schema=False)
@router.get("/viser/", include_in_schema=False)
async def viser_root(request: Request) -> JSONResponse:
    if _hub(request.app) is None:
        return JSONResponse({"detail": _off_reason(request.app)}, status_code=404)
    return JSONResponse({"detail": "3-D scenes open from a simulation: press “View in 3-D” "
                                   "beside the bench (chapter 8) or the wind sim (chapter 4)."},
                        status_code=404)


@router.get("/viser/{key}", include_in_schema=False)
async def viser_page_no_slash(request: Request, key: str) -> Response:
    hub = _hub(request.app)
    if hub is None:
        return JSONResponse({"detail": _off_reason(request.app)}, status_code=404)
    if hub.room(key) is None:
        return _no_key()
    # Viser's client derives its websocket from the page address minus one trailing slash
    return RedirectResponse(f"/viser/{key}/", status_code=307, headers=PAGE_HEADERS)


@router.get("/viser/{key}/", include_in_schema=False)
async def viser_page(request: Request, key: str) -> Response:
    hub = _hub(request.app)
    if hub is None:
        return JSONResponse({"detail": _off_reason(request.app)}, status_code=404)
    if hub.room(key) is None:
        return _no_key()
    raw, packed = _page()
    headers = dict(PAGE_HEADERS)
    if "gzip" in request.headers.get("accept-encoding", ""):
        headers["Content-Encoding"] = "gzip"
        headers["Vary"] = "Accept-Encoding"
        return Response(packed, media_type="text/html; charset=utf-8", headers=headers)
    return Response(raw, media_type="text/html; charset=utf-8", headers=headers)


def _blocked(data: bytes) -> bool:
    """True for a client message that must not reach Viser (a share-link request)."""
    try:
        msg = msgspec.msgpack.decode(data)
    except msgspec.DecodeError:
        return False   # Viser rejects it itself
    return isinstance(msg, dict) and msg.get("type") in BLOCKED_MESSAGES


@router.websocket("/viser/{key}")
async def viser_socket(websocket: WebSocket, key: str) -> None:
    hub = _hub(websocket.app)
    room = hub.room(key) if hub is not None else None
    if hub is None or room is None or not same_origin(websocket.headers.get("origin"),
                                       websocket.headers.get("host")):
        await websocket.close(_POLICY)   # before accept: the handshake is refused (HTTP 403)
        return
    offered = list(websocket.scope.get("subprotocols") or [])
    try:
        upstream = await Upstream.connect(hub.port, f"/{room.rid}", offered)
    except Exception:
        log.warning("could not reach the 3-D scene server", exc_info=True)
        await websocket.close(1011)
        return
    await websocket.accept(subprotocol=upstream.subprotocol)
    loop = asyncio.get_running_loop()
    done = asyncio.Event()

    def close_link() -> None:   # the room died: called from any thread
        loop.call_soon_threadsafe(done.set)
    room.links.add(close_link)
    if room.closed:
        done.set()

    async def to_viser() -> None:
        while True:
            event = await websocket.receive()
            if event["type"] == "websocket.disconnect":
                return
            data, text = event.get("bytes"), False
            if data is None:
                if event.get("text") is None:
                    continue
                data, text = event["text"].encode(), True
            if len(data) > MAX_CLIENT_MESSAGE:
                await websocket.close(1009)
                return
            if _blocked(data):
                continue
            await upstream.send(data, text)

    # Viser's frames go to the page's transport as they are, when the server lets us reach it
    to_page = asyncio.ensure_future(upstream.pump(websocket.scope.get(TRANSPORT),
                                                  websocket.send_bytes))
    tasks = [to_page, asyncio.ensure_future(to_viser()), asyncio.ensure_future(done.wait())]
    code = 1000
    try:
        await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
        closed = to_page.result() if to_page.done() and not to_page.exception() else None
        if closed not in (None, 1000, 1005, 1006):
            code = closed                # e.g. 1002: the page's Viser version does not match
        elif done.is_set():
            code = 1001                  # the session (and its key) ended
    except (WebSocketDisconnect, ConnectionError):
        pass
    finally:
        room.links.discard(close_link)
        for task in tasks:
            task.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
        await upstream.close()
        if websocket.application_state == WebSocketState.CONNECTED:
            try:
                await websocket.close(code)
            except (RuntimeError, WebSocketDisconnect):   # the page left first
                pass
