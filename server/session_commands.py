"""A sim socket's commands (SPEC §5 ``command``): the sim's own on a worker thread, against a
private copy of the sim for ``evaluate`` so the live episode keeps streaming, and the
server's own (``ServerCommand``) on the event loop. ``SessionCommands`` is the part of
``server.sessions.SimSession`` that runs them."""
from __future__ import annotations

import asyncio
import logging
import threading
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Awaitable, Callable

from starlette.websockets import WebSocketDisconnect

from sims.base import CommandError, ParamError, Sim

from . import protocol as P
from .sender import SlowClient

if TYPE_CHECKING:
    from .sessions import SimSession

log = logging.getLogger("lecture.sessions")

#: evaluations and other commands share a small pool: the event loop keeps the frames going
_command_pool = ThreadPoolExecutor(max_workers=2, thread_name_prefix="sim-command")


class CommandCancelled(Exception):
    """Raised in a command's worker thread at its next progress report once its session has
    gone: the work stops instead of running on for nobody."""


@dataclass(frozen=True)
class ServerCommand:
    """A command handled by the server for one sim's sockets.

    ``handler(session, args)`` is awaited on the event loop and returns the ``result`` data
    (raise ``CommandError`` for bad arguments: the client gets ``bad_params``)."""

    label: str
    handler: Callable[["SimSession", dict[str, Any]], Awaitable[dict]]
    help: str = ""
    args: dict[str, Any] = field(default_factory=lambda: {"type": "object", "properties": {}})

    def spec(self) -> dict:
        return {"label": self.label, "help": self.help, "args": self.args,
                "with_params": False, "returns_state": False, "server": True}


class SessionCommands:
    """Running a socket's commands; the session provides the rest."""

    sim: Sim | None
    sim_cls: type[Sim]
    models: Any
    server_commands: dict[str, ServerCommand]
    _gone: threading.Event

    async def send(self, msg: P._Msg | str) -> None: ...
    async def error(self, code: P.ErrorCode, message: str) -> None: ...
    async def send_frame(self, state: dict, full: bool = False) -> None: ...
    async def _settle(self) -> None: ...
    def _drop(self, reason: BaseException) -> None: ...
    def _state_changed(self) -> None: ...

    def _progress_sender(self, command: str) -> Callable[..., None]:
        loop = asyncio.get_running_loop()

        def progress(task: str, done: int, total: int, data: dict | None = None) -> None:
            msg = P.Progress(task=task, done=int(done), total=int(total), data=data,
                             kind="command", command=command)
            if self._gone.is_set():
                raise CommandCancelled(f"{command}: the session closed")
            loop.call_soon_threadsafe(lambda: asyncio.ensure_future(self._send_quietly(msg)))
        return progress

    async def _send_quietly(self, msg: P._Msg) -> None:  # a closed socket is noticed elsewhere
        try:
            await self.send(msg)
        except (SlowClient, WebSocketDisconnect, RuntimeError, OSError):
            pass

    async def _guarded(self, work: Awaitable[None]) -> None:
        """A command's coroutine: a client that stopped reading drops the session."""
        try:
            await work
        except SlowClient as e:
            self._drop(e)
        except (WebSocketDisconnect, RuntimeError):
            pass

    async def _run_command(self, name: str, args: dict) -> None:
        sim = self.sim
        assert sim is not None
        progress = self._progress_sender(name)
        spec = self.sim_cls.commands.get(name)
        live = spec is not None and spec.returns_state
        if live:
            await self._settle()
        # evaluate works on a private instance so the live episode is untouched
        target = sim if live else self.sim_cls(self.models)
        if not live:
            target.p = dict(sim.p)

        def work() -> dict:
            if self._gone.is_set():   # queued behind other sessions' work, and now unwanted
                raise CommandCancelled(f"{name}: the session closed")
            return target.command(name, args, progress)

        loop = asyncio.get_running_loop()
        try:
            data = await loop.run_in_executor(_command_pool, work)
        except CommandCancelled:
            return
        except (CommandError, ParamError) as e:
            await self.error("bad_params", str(e))
            return
        except Exception:
            log.exception("command %s on %s failed", name, self.sim_cls.id)
            await self.error("bad_params", f"the command {name!r} failed on the server")
            return
        await self.send(P.Result(name=name, data=data))
        if live:
            # a state command may start a new episode (e.g. a fresh batch of samples)
            self._state_changed()
            await self.send_frame(sim.state(), full=True)

    async def _run_server_command(self, name: str, args: dict) -> None:
        try:
            data = await self.server_commands[name].handler(self, args)  # type: ignore[arg-type]
        except (CommandError, ParamError) as e:
            await self.error("bad_params", str(e))
            return
        except Exception:
            log.exception("server command %s on %s failed", name, self.sim_cls.id)
            await self.error("bad_params", f"the command {name!r} failed on the server")
            return
        await self.send(P.Result(name=name, data=data))
