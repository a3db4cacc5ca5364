"""Heavy steps run on a worker thread: a step cancelled mid-way finishes, and settle says so."""
import asyncio
import threading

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
