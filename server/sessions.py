"""The session runner: paces one sim over one WebSocket (SPEC §5).

One ``SimSession`` per connection. A receive loop validates every client message and
answers errors without dropping the socket; a run task steps the sim and sends frames at
the requested rate; long commands (``evaluate``) run on a worker thread against a private
copy of the sim so the live episode keeps streaming. Everything is torn down on disconnect.
"""
from __future__ import annotations

import asyncio
import enum
import logging
import secrets
import time
from concurrent.futures import ThreadPoolExecutor
from typing import Any, Awaitable, Callable

from starlette.websockets import WebSocket, WebSocketDisconnect, WebSocketState

from sims.base import CommandError, ParamError, Sim, defaults, validate_params

from . import protocol as P

log = logging.getLogger("lecture.sessions")

#: evaluations and other commands share a small pool: the event loop keeps the frames going
_command_pool = ThreadPoolExecutor(max_workers=2, thread_name_prefix="sim-command")


class Phase(enum.Enum):
    IDLE = "idle"        # no episode, or paused
    RUNNING = "running"  # frames streaming
    DONE = "done"        # episode ended; needs a reset


class SimSession:
    def __init__(self, ws: WebSocket, sim_cls: type[Sim], models_for: Callable[..., Awaitable[Any]],
                 on_run: Callable[[], Awaitable[None]] | None = None,
                 clock: Callable[[], float] = time.monotonic):
        self.ws = ws
        self.sim_cls = sim_cls
        self.models_for = models_for
        self.on_run = on_run
        self.clock = clock
        self.sim: Sim | None = None
        self.models: Any = None
        self.phase = Phase.IDLE
        self.step_no = 0
        self.fps = P.DEFAULT_FPS
        self.run_task: asyncio.Task | None = None
        self.command_task: asyncio.Task | None = None
        self._send_lock = asyncio.Lock()
        self._window_start = 0.0
        self._window_count = 0

    # ---- sending --------------------------------------------------------------------------
    async def send(self, msg: P._Msg) -> None:
        text = P.dump(msg)
        async with self._send_lock:
            if self.ws.application_state == WebSocketState.CONNECTED:
                await self.ws.send_text(text)

    async def error(self, code: str, message: str) -> None:
        await self.send(P.Error(code=code, message=message))

    def _progress_sender(self) -> Callable[..., None]:
        loop = asyncio.get_running_loop()

        def progress(task: str, done: int, total: int, data: dict | None = None) -> None:
            msg = P.Progress(task=task, done=int(done), total=int(total), data=data)
            loop.call_soon_threadsafe(lambda: asyncio.ensure_future(self.send(msg)))
        return progress

    # ---- lifecycle ------------------------------------------------------------------------
    async def serve(self) -> None:
        await self.ws.accept()
        try:
            def on_progress(task: str, done: int, total: int) -> None:
                asyncio.ensure_future(self.send(P.Progress(task=f"training: {task}",
                                                           done=done, total=total)))
            loader = asyncio.ensure_future(self.models_for(self.sim_cls.id, on_progress))
            # keep reading while the models load, so a closed tab or a flood is noticed
            while not loader.done():
                receive = asyncio.ensure_future(self.ws.receive())
                finished, _ = await asyncio.wait({loader, receive},
                                                 return_when=asyncio.FIRST_COMPLETED)
                if receive in finished:
                    if not await self._handle_raw(receive.result(), loading=True):
                        loader.cancel()
                        return
                else:
                    receive.cancel()
            self.models = loader.result()
            self.sim = self.sim_cls(self.models)
            self.sim.reset(defaults(self.sim_cls.params), seed=secrets.randbelow(2**32))
            await self.send(P.Ready(sim=self.sim_cls.id, params=dict(self.sim.p),
                                    schema={k: v.schema() for k, v in self.sim_cls.params.items()},
                                    commands=list(self.sim_cls.commands), scene=self.sim.scene()))
            while True:
                raw = await self.ws.receive()
                if not await self._handle_raw(raw):
                    return
        except WebSocketDisconnect:
            pass
        except Exception:
            log.exception("sim session %s crashed", self.sim_cls.id)
            await self._close(1011)
        finally:
            await self._cleanup()

    async def _cleanup(self) -> None:
        for task in (self.run_task, self.command_task):
            if task is not None and not task.done():
                task.cancel()
        self.run_task = self.command_task = None

    async def _close(self, code: int) -> None:
        await self._cleanup()
        if self.ws.application_state == WebSocketState.CONNECTED:
            try:
                await self.ws.close(code)
            except RuntimeError:
                pass

    # ---- receiving ------------------------------------------------------------------------
    async def _handle_raw(self, raw: dict, loading: bool = False) -> bool:
        """Handle one ASGI receive event; False when the session is over."""
        if raw["type"] == "websocket.disconnect":
            return False
        now = self.clock()
        if now - self._window_start >= 1.0:
            self._window_start, self._window_count = now, 0
        self._window_count += 1
        if self._window_count > P.MAX_MESSAGES_PER_SECOND:
            await self.error("rate_limited", f"more than {P.MAX_MESSAGES_PER_SECOND} messages "
                                             "in one second; closing the connection")
            await self._close(1008)
            return False
        text = raw.get("text")
        if text is None:
            if raw.get("bytes") is not None and len(raw["bytes"]) > P.MAX_MESSAGE_BYTES:
                await self._too_large()
                return False
            await self.error("bad_message", "send text frames holding one JSON object each")
            return True
        if len(text) > P.MAX_MESSAGE_BYTES or len(text.encode()) > P.MAX_MESSAGE_BYTES:
            await self._too_large()
            return False
        try:
            msg = P.parse_client(text)
        except P.BadMessage as e:
            await self.error("bad_message", str(e))
            return True
        if loading:
            await self.error("busy", "the models for this simulation are still training; "
                                     "wait for the ready message")
            return True
        await self._dispatch(msg)
        return True

    async def _too_large(self) -> None:
        await self.error("too_large", f"messages must be at most {P.MAX_MESSAGE_BYTES} bytes")
        await self._close(1009)

    async def _dispatch(self, msg: Any) -> None:
        assert self.sim is not None
        if isinstance(msg, P.Pause):
            self._stop_running()
            return
        if isinstance(msg, P.Set):
            try:
                changes = validate_params(self.sim_cls.params, msg.params)
            except ParamError as e:
                await self.error("bad_params", str(e))
                return
            self.sim.set_params(changes)
            return
        if self.command_task is not None and not self.command_task.done():
            await self.error("busy", "a command is still running; wait for its result")
            return
        if isinstance(msg, P.Reset):
            try:
                changes = validate_params(self.sim_cls.params, msg.params)
            except ParamError as e:
                await self.error("bad_params", str(e))
                return
            self._stop_running()
            params = {**self.sim.p, **changes}
            seed = msg.seed if msg.seed is not None else secrets.randbelow(2**32)
            state = self.sim.reset(params, seed)
            self.step_no = 0
            self.phase = Phase.IDLE
            await self.send(P.Frame(step=0, state=state))
        elif isinstance(msg, P.Run):
            if self.phase is Phase.DONE:
                await self.error("bad_message", "the episode has ended; send reset to start another")
                return
            self.fps = msg.fps
            if self.phase is not Phase.RUNNING:
                self.phase = Phase.RUNNING
                self.run_task = asyncio.ensure_future(self._run())
                if self.on_run is not None:
                    asyncio.ensure_future(self.on_run())
        elif isinstance(msg, P.Step):
            if self.phase is Phase.DONE:
                await self.error("bad_message", "the episode has ended; send reset to start another")
                return
            self._stop_running()
            await self._advance()
        elif isinstance(msg, P.Command):
            if msg.name not in self.sim_cls.commands:
                await self.error("unknown_command", f"unknown command {msg.name!r}; this sim "
                                                    f"knows {list(self.sim_cls.commands)}")
                return
            if msg.name in self.sim_cls.state_commands:
                self._stop_running()
            self.command_task = asyncio.ensure_future(self._command(msg.name, msg.args))

    # ---- running --------------------------------------------------------------------------
    def _stop_running(self) -> None:
        if self.run_task is not None and not self.run_task.done():
            self.run_task.cancel()
        self.run_task = None
        if self.phase is Phase.RUNNING:
            self.phase = Phase.IDLE

    async def _advance(self) -> bool:
        """One step and its frame (and ``done``); False when the episode is over."""
        assert self.sim is not None
        state = self.sim.step()
        self.step_no += 1
        await self.send(P.Frame(step=self.step_no, state=state))
        if self.sim.done:
            self.phase = Phase.DONE
            await self.send(P.Done(summary=self.sim.summary()))
            return False
        return True

    async def _run(self) -> None:
        loop = asyncio.get_running_loop()
        next_at = loop.time()
        try:
            while self.phase is Phase.RUNNING:
                if not await self._advance():
                    break
                if self.fps > 0:
                    # the rate is read each step, so a later `run` can change it live
                    next_at += 1.0 / self.fps
                    delay = next_at - loop.time()
                    if delay > 0:
                        await asyncio.sleep(delay)
                    else:  # fell behind: don't burst to catch up
                        next_at = loop.time()
                        await asyncio.sleep(0)
                else:
                    await asyncio.sleep(0)
        except (WebSocketDisconnect, RuntimeError):
            self.phase = Phase.IDLE

    async def _command(self, name: str, args: dict) -> None:
        assert self.sim is not None
        progress = self._progress_sender()
        live = name in self.sim_cls.state_commands
        # evaluate works on a private instance so the live episode is untouched
        target = self.sim if live else self.sim_cls(self.models)
        if not live:
            target.p = dict(self.sim.p)
        loop = asyncio.get_running_loop()
        try:
            data = await loop.run_in_executor(_command_pool, target.command, name, args, progress)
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
            self.phase = Phase.DONE if self.sim.done else (
                Phase.IDLE if self.phase is Phase.DONE else self.phase)
            await self.send(P.Frame(step=self.step_no, state=self.sim.state()))
