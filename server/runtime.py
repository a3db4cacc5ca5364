"""Model loading and training shared by every session of the process.

Training runs one sim at a time on a background thread (the machine has two cores and the
event loop must keep answering). Sessions that need a sim still training subscribe to its
progress and wait without blocking the loop.
"""
from __future__ import annotations

import asyncio
import logging
import threading
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Any, Callable

from sims.base import Sim
from sims.cache import ModelCache

from .first_messages import manifest_with
from .heap import freeze_long_lived

log = logging.getLogger("lecture.runtime")

Listener = Callable[[str, int, int], None]
#: ``factory(session)`` → an observer for that session (see ``server.sessions``), or None
ObserverFactory = Callable[[Any], Any]


class SimRuntime:
    def __init__(self, cache: ModelCache, sims: dict[str, type[Sim]], freeze_heap: bool = False):
        self.cache = cache
        self.sims = sims
        self.freeze_heap = freeze_heap   # loaded models out of the collector's walk
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="train")
        self._futures: dict[str, Future] = {}
        self._progress: dict[str, tuple[str, int, int]] = {}
        self._listeners: dict[str, set[Listener]] = {}
        self._lock = threading.Lock()
        #: sim id → name → ``server.sessions.ServerCommand`` (see ``register_command``)
        self.server_commands: dict[str, dict[str, Any]] = {}
        #: sim id → observer factories called for each new session of that sim
        self.observer_factories: dict[str, list[ObserverFactory]] = {}

    # ---- extensions of the sessions (docs/SIM_GUIDE.md) -----------------------------------
    def register_command(self, sim_id: str, name: str, command: Any) -> None:
        """Answer ``command`` ``name`` on every new socket of ``sim_id`` with a
        ``server.sessions.ServerCommand``; it appears in that sim's manifest."""
        if sim_id not in self.sims:
            raise KeyError(f"unknown simulation {sim_id!r}; known: {sorted(self.sims)}")
        if name == "evaluate" or name in self.sims[sim_id].commands:
            raise ValueError(f"{sim_id} already has a command {name!r}")
        self.server_commands.setdefault(sim_id, {})[name] = command

    def add_observer(self, sim_id: str, factory: ObserverFactory) -> None:
        """Call ``factory(session)`` for every new session of ``sim_id``; a non-None result
        joins ``session.observers``."""
        if sim_id not in self.sims:
            raise KeyError(f"unknown simulation {sim_id!r}; known: {sorted(self.sims)}")
        self.observer_factories.setdefault(sim_id, []).append(factory)

    def manifest(self, sim_id: str) -> dict:
        """A sim's manifest with the server commands registered for it."""
        return manifest_with(self.sims[sim_id], self.server_commands.get(sim_id))

    # ---- status ---------------------------------------------------------------------------
    def status(self) -> dict[str, str]:
        out = {}
        for sim_id, cls in self.sims.items():
            fut = self._futures.get(sim_id)
            if fut is None:
                out[sim_id] = "cached" if self.cache.is_cached(cls) else "untrained"
            elif fut.cancelled():
                out[sim_id] = "untrained"
            elif fut.done():
                out[sim_id] = "error" if fut.exception() else "ready"
            else:
                out[sim_id] = "training" if sim_id in self._progress else "queued"
        return out

    # ---- loading --------------------------------------------------------------------------
    def ensure(self, sim_id: str) -> Future:
        """Start (or join) loading/training a sim's models; returns its future."""
        with self._lock:
            fut = self._futures.get(sim_id)
            if fut is None or fut.cancelled() or (fut.done() and fut.exception() is not None):
                fut = self._pool.submit(self._load, sim_id)
                self._futures[sim_id] = fut
            return fut

    def ensure_all(self) -> None:
        for sim_id in self.sims:
            self.ensure(sim_id)

    def _load(self, sim_id: str) -> Any:
        cls = self.sims[sim_id]

        def progress(task: str, done: int, total: int, data: dict | None = None) -> None:
            self._progress[sim_id] = (task, done, total)
            for listener in list(self._listeners.get(sim_id, ())):
                try:
                    listener(task, done, total)
                except Exception:  # a closed session must not break training
                    pass

        try:
            if not self.cache.is_cached(cls):
                log.info("training models for %s", sim_id)
            models = self.cache.load_or_train(cls, progress)
            if self.freeze_heap:   # the loaded models live as long as the process
                freeze_long_lived()
            return models
        except Exception:
            log.exception("training %s failed", sim_id)
            raise
        finally:
            self._progress.pop(sim_id, None)

    async def models(self, sim_id: str, on_progress: Listener | None = None) -> Any:
        """Await a sim's models; ``on_progress`` is called on the event loop while training."""
        fut = self.ensure(sim_id)
        if fut.done():
            return fut.result()
        # shielded: a session that goes away must never cancel the shared training job
        wrapped = asyncio.wrap_future(fut)
        try:  # a cache hit loads in milliseconds: say nothing about training then
            return await asyncio.wait_for(asyncio.shield(wrapped), timeout=0.3)
        except asyncio.TimeoutError:
            pass
        loop = asyncio.get_running_loop()
        listener = None
        if on_progress is not None:
            def listener(task: str, done: int, total: int) -> None:
                loop.call_soon_threadsafe(on_progress, task, done, total)
            self._listeners.setdefault(sim_id, set()).add(listener)
            if sim_id in self._progress:
                on_progress(*self._progress[sim_id])
            else:
                on_progress("waiting for training", 0, 1)
        try:
            return await asyncio.shield(wrapped)
        finally:
            if listener is not None:
                self._listeners.get(sim_id, set()).discard(listener)

    def shutdown(self) -> None:
        self._pool.shutdown(wait=False, cancel_futures=True)
