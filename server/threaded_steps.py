"""Heavy sim steps on a worker thread (``Sim.threaded_step``, e.g. a GAIL round of tens of
milliseconds): on the event loop, such a step would hold up every other session's frames.

One worker shared by every session. A second was tried (a step's numpy calls let go of the
GIL, so two sessions' rounds could overlap): on the 2-core target, 20 gail sessions at 5 fps
then cost 18.3 ms of CPU a frame instead of 10.4 and got 76 frames/s instead of 100 — two
threads passing the GIL back and forth between hundreds of small numpy calls a round, and
competing with the event loop for the second core. Nor did the worker handing the GIL to the
event loop sooner help 20 gail sessions starting at once (first frame after ``run``, median
of 7 runs on a loaded host: 166 ms as is, 170 with ``sys.setswitchinterval(0.001)``; of 3:
166 with 0.0002, and a ``time.sleep(0)`` between a round's parts or D's steps made p99 worse):
their first frames wait mostly in this worker's queue, a round each ahead of them. One step at a time per session: its
run task awaits each step before asking for the next. A step cancelled before it starts
(pause, close) never runs; once running it cannot be stopped, so it finishes on its own and
``settle()`` waits for it before anything else touches the sim.
"""
from __future__ import annotations

import asyncio
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Any


#: the step worker shared by every session of the process
_pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="sim-step")


class ThreadedSteps:
    """One session's steps on the worker."""

    def __init__(self) -> None:
        self._held: Future | None = None   # the step under way, or done and not yet taken

    async def step(self, sim: Any) -> dict:
        """``sim.step()`` on the worker; its state once done (``settle()`` first)."""
        held = self._held = _pool.submit(sim.step)
        try:
            state = await asyncio.shield(asyncio.wrap_future(held))
        except asyncio.CancelledError:
            held.cancel()
            raise
        self._held = None
        return state

    async def settle(self) -> int:
        """Wait for the step under way, if any: 1 if it ran to the end (a step whose frame
        was never sent: its run was paused or closed meanwhile), else 0."""
        held = self._held
        if held is None:
            return 0
        await asyncio.wait({asyncio.wrap_future(held)})
        if self._held is not held:      # another caller took it meanwhile
            return 0
        self._held = None
        return int(not held.cancelled() and held.exception() is None)
