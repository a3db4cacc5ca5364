"""The session runner: paces one sim over one WebSocket (SPEC §5).

One ``SimSession`` per connection. A receive loop parses every client message and answers
errors without dropping the socket; the loop's pacer (``server.pacer``) steps the running
episode and sends its frames at the requested rate; long commands (``evaluate``) run on a
worker thread against a private copy of the sim so the live episode keeps streaming
(``server.session_commands``). Everything is torn down on disconnect.

The sim validates its own params and command arguments (``sims.base``); the runner only maps
its errors to protocol codes. Two extension points (docs/SIM_GUIDE.md):

* ``session.observers``: objects told about the episode — each may define any of
  ``on_reset(sim)``, ``on_frame(sim, step, state)``, ``on_params(params)``, ``on_phase(phase)``
  and ``on_close()``. They run on the event loop and must be quick; an observer that raises
  is logged and dropped, never the session.
* ``server_commands``: commands the server answers instead of the sim (``ServerCommand``),
  published in the manifest with ``server: true``.

The frame path is short (a class's 6000 frames a second share one core): one tick task per
event loop steps every running session due (``server.pacer``: no task or timer per session),
each frame is written on that turn without a timer per send (``server.sender``), the first
frame of a run goes from the ``run`` handler itself, observers are looked up once per hook,
``ready`` is built once per sim (``server.first_messages``). A sim with a heavy step
(``Sim.threaded_step``) steps on a worker thread from a run task of its own, one step at a
time per session, so other sessions' frames go on meanwhile; so does a run at ``fps`` 0.
"""
from __future__ import annotations

import asyncio
import enum
import logging
import secrets
import threading
import time
from typing import Any, Awaitable, Callable

from starlette.types import Message
from starlette.websockets import WebSocket, WebSocketDisconnect, WebSocketState

from sims.base import ParamError, Sim

from . import protocol as P
from .first_messages import manifest_with, ready_of, scene_of
from .pacer import Pacer, pacer
from .sender import Sender, SlowClient, run_now
from .session_commands import CommandCancelled, ServerCommand, SessionCommands
from .threaded_steps import ThreadedSteps

__all__ = ["CommandCancelled", "Phase", "ServerCommand", "SimSession", "SlowClient",
           "manifest_with", "ready_of", "scene_of"]

log = logging.getLogger("lecture.sessions")

#: a send that cannot be written for this long (the client stopped reading its socket and the
#: transport's buffer is full) ends the session: the server never buffers without bound
SEND_TIMEOUT_S = 10.0

EPISODE_OVER = "the episode has ended; send reset to start another"


class Phase(enum.Enum):
    IDLE = "idle"        # no episode, or paused
    RUNNING = "running"  # frames streaming
    DONE = "done"        # episode ended; needs a reset


class SimSession(SessionCommands):
    def __init__(self, ws: WebSocket, sim_cls: type[Sim], models_for: Callable[..., Awaitable[Any]],
                 on_run: Callable[[], Awaitable[None] | None] | None = None,
                 clock: Callable[[], float] = time.monotonic,
                 server_commands: dict[str, ServerCommand] | None = None,
                 observers: list[Any] | None = None, frames: P.FrameEncoding = "full",
                 send_timeout: float | None = None):
        self.ws = ws
        #: ``delta``: frames after the first of an episode carry only what changed (SPEC §5
        #: addition; the client asks for it when it connects)
        self.frames = frames
        self.send_timeout = SEND_TIMEOUT_S if send_timeout is None else send_timeout
        self._last_state: dict | None = None   # what the client holds (delta frames)
        self._gone = threading.Event()         # set when the session ends: commands stop
        self._dropped: BaseException | None = None   # why a task ended serve() (a stuck send)
        self._receiving: asyncio.Task | None = None   # serve()'s task, waiting for a message
        self.sim_cls = sim_cls
        self.models_for = models_for
        self.on_run = on_run
        self.clock = clock
        self.server_commands = dict(server_commands or {})
        #: see the module docstring; append before or during the session
        self.observers: list[Any] = list(observers or [])
        self.sim: Sim | None = None
        self.models: Any = None
        #: whose socket this is, once known: a future of the student's id (None: nobody's),
        #: set by the router; None when the socket came without a token
        self.owner: asyncio.Future | None = None
        self._phase = Phase.IDLE
        self.step_no = 0
        self.fps = P.DEFAULT_FPS
        self.run_task: asyncio.Task | None = None
        self.command_task: asyncio.Task | None = None
        self.sender = Sender(ws, self.send_timeout)
        self._window_start = 0.0
        self._window_count = 0
        self._hooks: dict[str, tuple[int, list]] = {}   # hook → (len(observers), bound methods)
        self._steps = ThreadedSteps()                   # Sim.threaded_step only
        self._pacer: Pacer | None = None                # the loop's, once running
        self._next_at = 0.0                             # the next paced frame (loop time)

    # ---- the manifest and the observers ---------------------------------------------------
    def manifest(self) -> dict:
        return manifest_with(self.sim_cls, self.server_commands)

    def command_names(self) -> list[str]:
        return [*self.sim_cls.command_names(), *self.server_commands]

    def notify(self, hook: str, *args: Any) -> None:
        held = self._hooks.get(hook)
        if held is None or held[0] != len(self.observers):   # observers are appended
            fns = [(obs, fn) for obs in self.observers
                   if (fn := getattr(obs, hook, None)) is not None]
            held = self._hooks[hook] = (len(self.observers), fns)
        for obs, fn in held[1]:
            try:
                fn(*args)
            except Exception:
                log.exception("observer %r failed in %s; dropped", obs, hook)
                if obs in self.observers:
                    self.observers.remove(obs)
                self._hooks.clear()

    @property
    def phase(self) -> Phase:
        return self._phase

    @phase.setter
    def phase(self, value: Phase) -> None:
        if value is not self._phase:
            self._phase = value
            self.notify("on_phase", value)

    # ---- sending --------------------------------------------------------------------------
    async def send(self, msg: P._Msg | str) -> None:
        """Send one message (SlowClient once a send has waited over ``send_timeout``)."""
        await self.sender.send(msg if isinstance(msg, str) else P.dump(msg))

    async def error(self, code: P.ErrorCode, message: str) -> None:
        await self.send(P.Error(code=code, message=message))

    async def send_frame(self, state: dict, full: bool = False) -> None:
        """Send the episode's frame; on a ``delta`` socket only what changed since the last
        one, unless ``full`` (a new episode, or a command changed the state)."""
        await self.send(self._frame_text(state, full))

    def _frame_text(self, state: dict, full: bool = False) -> str:
        """The frame of ``state`` as sent (observers told of it): the whole state, or on a
        ``delta`` socket what changed since the frame before, unless ``full``."""
        assert self.sim is not None
        self.notify("on_frame", self.sim, self.step_no, state)
        if self.frames == "delta":
            delta = None if full else P.frame_delta(self._last_state, state)
            self._last_state = P.snapshot(state)
            if delta is not None:
                return P.frame_text(self.step_no, **delta)
        return P.frame_text(self.step_no, state)

    def _send_now(self, text: str) -> None:
        """Send on this turn (the pacer's path); a send that has to wait finishes as a task
        whose failure stops the run (``_sent``)."""
        task = self.sender.send_nowait(text)
        if task is not None:
            task.add_done_callback(self._sent)

    def _sent(self, task: asyncio.Future) -> None:
        if task.cancelled() or task.exception() is None:
            return
        e = task.exception()
        if isinstance(e, SlowClient):
            self._stop_running()
            self._drop(e)
        elif isinstance(e, (WebSocketDisconnect, RuntimeError, OSError)):
            self._stop_running()
        else:
            log.error("sending a frame of %s failed", self.sim_cls.id, exc_info=e)
            self._stop_running()

    # ---- lifecycle ------------------------------------------------------------------------
    def _drop(self, reason: BaseException) -> None:  # from a task: the client stopped reading
        if self._dropped is None:
            self._dropped = reason
            if self._receiving is not None:
                self._receiving.cancel()

    async def _receive(self) -> Message:
        """The next ASGI receive event, or SlowClient once a task has dropped the session
        (it cancels the wait: no task or wait set per message, one turn of the loop)."""
        if self._dropped is not None:
            raise self._dropped
        task = self._receiving = asyncio.current_task()
        try:
            return await self.ws.receive()
        except asyncio.CancelledError:
            if self._dropped is None or task is None or task.uncancel() > 0:
                raise                  # not (only) ours: the server is shutting down
            raise self._dropped from None
        finally:
            self._receiving = None

    async def serve(self) -> None:
        await self.ws.accept()
        watchdog = asyncio.ensure_future(self.sender.watch())
        try:
            def on_progress(task: str, done: int, total: int) -> None:
                asyncio.ensure_future(self._send_quietly(P.Progress(
                    task=task, done=done, total=total, kind="training")))
            # models already loaded come back on this turn: ready goes without a task
            loader = run_now(self.models_for(self.sim_cls.id, on_progress))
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
            self.sim.reset(None, seed=secrets.randbelow(2**32))
            self.notify("on_reset", self.sim)
            await self.send(ready_of(self.sim, self.manifest(), self.command_names()))
            while True:
                raw = await self._receive()
                if not await self._handle_raw(raw):
                    return
        except WebSocketDisconnect:
            pass
        except SlowClient as e:
            log.warning("sim session %s dropped: the client stopped reading (%s)",
                        self.sim_cls.id, e)
            await self._cleanup()
            try:  # the close frame may not get through either: don't wait for it long
                await asyncio.wait_for(self.ws.close(1008), 1.0)
            except (asyncio.TimeoutError, RuntimeError, OSError):
                pass
        except Exception:
            log.exception("sim session %s crashed", self.sim_cls.id)
            await self._close(1011)
        finally:
            watchdog.cancel()
            await self._cleanup()
            self.notify("on_close")

    async def _cleanup(self) -> None:
        self._gone.set()
        self._unpace()
        if self.command_task is not None and not self.command_task.done():
            self.command_task.cancel()
        self.command_task = None
        if self._phase is Phase.RUNNING:
            self.phase = Phase.IDLE

    async def _close(self, code: int) -> None:
        await self._cleanup()
        if self.ws.application_state == WebSocketState.CONNECTED:
            try:
                await self.ws.close(code)
            except RuntimeError:
                pass

    # ---- receiving ------------------------------------------------------------------------
    async def _handle_raw(self, raw: Message, loading: bool = False) -> bool:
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
        sim = self.sim
        assert sim is not None
        if isinstance(msg, P.Pause):
            self._stop_running()
            return
        if isinstance(msg, P.Set):
            await self._settle()
            try:
                changes = sim.set_params(msg.params)
            except ParamError as e:
                await self.error("bad_params", str(e))
                return
            self.notify("on_params", changes)
            return
        if self.command_task is not None and not self.command_task.done():
            await self.error("busy", "a command is still running; wait for its result")
            return
        await self._settle()
        if isinstance(msg, P.Reset):
            seed = msg.seed if msg.seed is not None else secrets.randbelow(2**32)
            try:  # all-or-nothing: a refused reset leaves the episode as it was
                state = sim.reset({**sim.p, **(msg.params or {})}, seed)
            except ParamError as e:
                await self.error("bad_params", str(e))
                return
            self._stop_running()
            self.step_no = 0
            self.phase = Phase.IDLE
            self.notify("on_reset", sim)
            await self.send_frame(state, full=True)
        elif isinstance(msg, P.Run):
            if self.phase is Phase.DONE:
                await self.error("episode_over", EPISODE_OVER)
                return
            paced = self._paced()
            self.fps = msg.fps
            if self.phase is not Phase.RUNNING:
                self.phase = Phase.RUNNING
                if self.on_run is not None and (told := self.on_run()) is not None:
                    asyncio.ensure_future(told)
                if self.sim_cls.threaded_step:
                    self.run_task = asyncio.ensure_future(self._run())
                elif self._step_now():     # the first frame goes now, from this handler
                    self._pace(first=True)
            elif paced != self._paced():   # a new rate that the other way runs (fps 0)
                self._unpace()
                self._pace(first=False)
        elif isinstance(msg, P.Step):
            if self.phase is Phase.DONE:
                await self.error("episode_over", EPISODE_OVER)
                return
            self._stop_running()
            await self._advance()
        elif isinstance(msg, P.Command):
            if msg.name in self.server_commands:
                self.command_task = asyncio.ensure_future(
                    self._guarded(self._run_server_command(msg.name, msg.args)))
                return
            spec = self.sim_cls.commands.get(msg.name)
            if spec is None and msg.name != "evaluate":
                await self.error("unknown_command", f"unknown command {msg.name!r}; this sim "
                                                    f"knows {self.command_names()}")
                return
            if spec is not None and spec.returns_state:
                self._stop_running()
            self.command_task = asyncio.ensure_future(
                self._guarded(self._run_command(msg.name, msg.args)))

    # ---- running --------------------------------------------------------------------------
    def _paced(self) -> bool:
        """Stepped by the loop's pacer (else by a run task of its own: a threaded step, or as
        fast as possible)."""
        return self.fps > 0 and not self.sim_cls.threaded_step

    def _pace(self, first: bool) -> None:
        """Keep the running episode's frames coming; ``first``: one was just sent."""
        if self._paced():
            if self._pacer is None:
                self._pacer = pacer()
            now = self._pacer.loop.time()
            self._next_at = now + 1.0 / self.fps
            self._pacer.add(self, self._next_at)
        else:
            self.run_task = asyncio.ensure_future(self._run(first=first))

    def _unpace(self) -> None:
        if self.run_task is not None and not self.run_task.done():
            self.run_task.cancel()
        self.run_task = None
        if self._pacer is not None:
            self._pacer.remove(self)

    def _stop_running(self) -> None:
        self._unpace()
        if self.phase is Phase.RUNNING:
            self.phase = Phase.IDLE

    async def _settle(self) -> None:
        """Wait for a threaded step under way: nothing else touches the sim meanwhile (one
        whose run was paused still counts as a step)."""
        self.step_no += await self._steps.settle()

    def _step_now(self) -> bool:
        """One step and its frame (and ``done``), sent on this turn; False when the episode
        is over or the socket has gone."""
        sim = self.sim
        assert sim is not None
        try:
            state = sim.step()
            self.step_no += 1
            self._send_now(self._frame_text(state))
            if sim.done:
                self.phase = Phase.DONE
                self._send_now(P.dump(P.Done(summary=sim.summary())))
                return False
        except (WebSocketDisconnect, RuntimeError, OSError):
            self._stop_running()
            return False
        return True

    def _tick(self, now: float) -> float | None:
        """The pacer's call: the next frame if due; when the one after is due (loop time), or
        None once the run has stopped."""
        if self._phase is not Phase.RUNNING or not self._paced():
            return None
        interval = 1.0 / self.fps
        if self.sender.busy:        # the last frame is still waiting for the client
            return now + interval
        if not self._step_now():
            return None
        # the rate is read each step, so a later `run` can change it live
        self._next_at += interval
        if self._next_at < now:     # fell behind: don't burst to catch up
            self._next_at = now
        return self._next_at

    async def _advance(self) -> bool:
        """One step and its frame (and ``done``); False when the episode is over."""
        sim = self.sim
        assert sim is not None
        if self.sim_cls.threaded_step:
            await self._settle()
            state = await self._steps.step(sim)
        else:
            state = sim.step()
        self.step_no += 1
        await self.send_frame(state)
        if sim.done:
            self.phase = Phase.DONE
            await self.send(P.Done(summary=sim.summary()))
            return False
        return True

    async def _run(self, first: bool = False) -> None:
        """Frames at ``fps`` while running, on a task of this session's own: a threaded
        step, or ``fps`` 0 (as fast as possible); ``first``: the first one was sent already."""
        loop = asyncio.get_running_loop()
        next_at = loop.time()
        try:
            while self.phase is Phase.RUNNING:
                if first:
                    first = False
                elif not await self._advance():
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
        except SlowClient as e:
            self.phase = Phase.IDLE
            self._drop(e)

    def _state_changed(self) -> None:
        """After a state command: it may have started a new episode (e.g. a fresh batch of
        samples) or ended one."""
        assert self.sim is not None
        self.phase = Phase.DONE if self.sim.done else (
            Phase.IDLE if self.phase is Phase.DONE else self.phase)
