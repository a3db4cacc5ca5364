"""Heavy steps share a pool with a worker per core: two sessions' steps run at once."""
import asyncio
import threading

import pytest

from server import threaded_steps
from server.threaded_steps import ThreadedSteps


class MeetingSim:
    """A step that returns only once ``n`` steps are inside ``step`` together."""

    def __init__(self, barrier: threading.Barrier):
        self.barrier = barrier
        self.steps = 0

    def step(self) -> dict:
        self.barrier.wait(timeout=5)
        self.steps += 1
        return {"step": self.steps}


def test_a_worker_per_core():
    assert threaded_steps.workers() >= 1
    assert threaded_steps._pool._max_workers == threaded_steps.workers()


@pytest.mark.skipif(threaded_steps.workers() < 2, reason="one core: one worker")
def test_two_sessions_step_at_once():
    barrier = threading.Barrier(2)
    sims = [MeetingSim(barrier), MeetingSim(barrier)]

    async def both():
        return await asyncio.gather(*(ThreadedSteps().step(s) for s in sims))

    # on one worker the first step would wait at the barrier for the second forever (5 s)
    assert asyncio.run(both()) == [{"step": 1}, {"step": 1}]


def test_settle_waits_for_a_step_under_way():
    """A run cancelled while its step runs: the step finishes, and settle says it did."""
    barrier = threading.Barrier(2)
    sim, steps = MeetingSim(barrier), ThreadedSteps()

    async def run():
        task = asyncio.ensure_future(steps.step(sim))
        await asyncio.sleep(0.05)
        task.cancel()
        await asyncio.sleep(0)
        assert sim.steps == 0                    # still inside step, waiting at the barrier
        threading.Timer(0.05, barrier.wait).start()
        return await steps.settle()

    assert asyncio.run(run()) == 1 and sim.steps == 1
