"""3-D scenes with Viser (SPEC §9): the bench and the wind sim, per student, in the browser.

In the app process:

* ``hub.py`` — the rooms (one per watched sim session, named by an unguessable key), the
  throttled feed of their states to the scene process, and that process's start, stop and
  restart (``process.py``; the pipe's encoding is ``link.py``).
* ``observer.py`` — the session observer that feeds a room, and the ``view3d`` command.
* ``proxy.py`` — ``/viser/<key>/``: Viser's page and websocket through the main app.

In the scene process (``child.py``, one per app process), which costs the app nothing:

* ``scene_server.py`` — the one Viser server (127.0.0.1, internal port) and its update pump.
* ``scenes.py`` — the bench and wind scenes, built per viewer from the sim's own dicts.

``start(app, settings)`` / ``stop(app)`` run in the app's lifespan; ``app.state.viser`` is the
hub, or None with ``app.state.viser_off_reason`` saying why. The web parts (``router``,
``PageSecurity``) load on first use, so the scene process never imports the web framework.
"""
from __future__ import annotations

import asyncio
import logging
from typing import Any

from .hub import Room, ViserHub, ViserUnavailable
from .observer import SceneObserver, view3d

log = logging.getLogger("lecture.viser")

__all__ = ["PageSecurity", "Room", "SceneObserver", "ViserHub", "ViserUnavailable", "router",
           "start", "stop", "view3d", "view3d_for"]

#: seconds ``view3d`` waits to learn whose socket it is asked on (class mode)
OWNER_WAIT_S = 10.0
OFF_REASON = ("The 3-D view is off on this server: it was started with --no-viser. "
              "The 2-D simulation above shows the same run.")


def __getattr__(name: str) -> Any:
    if name in ("router", "PageSecurity"):
        from . import proxy
        return getattr(proxy, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def _register_view3d(app: Any) -> None:
    """``view3d`` on every bench and wind socket (it answers with the reason when off)."""
    from sims.base import CommandError

    from ..sessions import ServerCommand
    from .scenes import VIEWS

    async def handler(session: Any, args: dict) -> dict:
        if args:
            raise CommandError(f"view3d takes no arguments, got {sorted(args)}")
        if getattr(app.state.settings, "class_mode", False) and await _student_of(session) is None:
            raise CommandError("the 3-D view is for signed-in students: open the lecture "
                               "from your class link first")
        try:
            return view3d_for(app, session)
        except ViserUnavailable as e:
            raise CommandError(str(e)) from None

    runtime = app.state.runtime
    for sim_id in VIEWS:
        if sim_id in runtime.sims:
            runtime.register_command(sim_id, "view3d", ServerCommand(
                "View in 3-D", handler,
                help="a private 3-D view of this run, in the page or a new tab (SPEC §9)"))


async def _student_of(session: Any) -> str | None:
    """The student a socket belongs to, waiting for its lookup (done beside the handshake,
    so a command sent right after ``ready`` may arrive before it); None if nobody's."""
    owner = getattr(session, "owner", None)
    if owner is None:
        return None
    try:
        return await asyncio.wait_for(asyncio.shield(owner), OWNER_WAIT_S)
    except Exception:     # the lookup failed or the database is slow: treated as nobody's
        log.warning("the owner of a sim socket was not known in time for view3d")
        return None


def start(app: Any, settings: Any) -> None:
    """Start the hub unless the settings turn it off; never fails the app's start-up."""
    app.state.viser = None
    app.state.viser_off_reason = None
    if hasattr(app.state, "runtime"):
        _register_view3d(app)
    if not getattr(settings, "viser", True):
        app.state.viser_off_reason = OFF_REASON
        return
    hub = ViserHub()
    try:
        hub.start()
    except Exception as e:   # missing package, no free port: the lecture still runs in 2-D
        log.exception("the 3-D scene server did not start")
        app.state.viser_off_reason = (f"The 3-D view is unavailable: its server did not start "
                                      f"({type(e).__name__}: {e}).")
        return
    app.state.viser = hub
    runtime = getattr(app.state, "runtime", None)
    if runtime is not None and "wind" in runtime.sims and not getattr(app.state, "viser_tracks", False):
        # the wind state has no trail: keep each episode's samples for a view opened later
        runtime.add_observer("wind", lambda session: SceneObserver(app.state.viser)
                             if app.state.viser is not None else None)
        app.state.viser_tracks = True


def stop(app: Any) -> None:
    """Stop the hub (frees Viser's port and threads)."""
    hub = getattr(app.state, "viser", None)
    app.state.viser = None
    if hub is not None:
        hub.stop()


def view3d_for(app: Any, session: Any) -> dict:
    """``view3d`` for a session of this app: ``{"url": ...}`` or ``ViserUnavailable``."""
    return view3d(getattr(app.state, "viser", None), session,
                  getattr(app.state, "viser_off_reason", None))
