"""Test helpers that are not fixtures: a tiny deterministic sim for protocol tests."""
from __future__ import annotations

import numpy as np

from server import protocol as P
from sims.base import Command, Param, Sim, StateModel


def recv(ws) -> dict:
    """The next server message on a test WebSocket, checked against the protocol schema."""
    msg = ws.receive_json()
    P.server_adapter.validate_python(msg)
    return msg


class CounterState(StateModel):
    x: float
    """position of the walker"""
    t: int
    """steps taken"""
    drift: float


class CounterScene(StateModel):
    width: int


class CounterSim(Sim):
    """A random walk with a drift parameter: small, seeded, and quick to step."""

    id = "counter"
    title = "Counter"
    chapter = 0
    params = {"drift": Param("float", 0.0, min=-1.0, max=1.0),
              "horizon": Param("int", 20, min=1, max=10_000),
              "mode": Param("choice", "a", choices=("a", "b"))}
    commands = {"bump": Command("Bump", returns_state=True),
                # starts the episode over, as a sampler's "new batch" does
                "rewind": Command("Rewind", returns_state=True)}
    State, Scene = CounterState, CounterScene

    def scene(self) -> dict:
        return {"width": 1}

    def start(self, seed):
        self.rng = np.random.default_rng(seed)
        self.x, self.t = 0.0, 0

    def step(self):
        self.x += self.p["drift"] + float(self.rng.normal())
        self.t += 1
        return self.state()

    def state(self):
        return {"x": round(self.x, 6), "t": self.t, "drift": self.p["drift"]}

    @property
    def done(self):
        return self.t >= self.p["horizon"]

    def summary(self):
        return {"final": round(self.x, 6), "steps": self.t}

    def cmd_bump(self, args, progress):
        self.x += 100.0
        return {"x": self.x}

    def cmd_rewind(self, args, progress):
        self.t = 0
        return {"t": 0}

    def evaluate(self, *, progress=None, episodes=100, seed=0, **params):
        finals = []
        for i in range(episodes):
            self.reset({**self.p, **params}, seed + i)
            while not self.done:
                self.step()
            finals.append(self.x)
            if progress:
                progress("evaluate", i + 1, episodes)
        return {"mean_final": float(np.mean(finals)), "episodes": episodes}


class SlowTrainingSim(CounterSim):
    """A counter whose training waits for ``release`` — to watch start-up not blocking."""

    id = "slow"
    import threading as _threading
    release = _threading.Event()

    @classmethod
    def config(cls):
        return ("slow", id(cls.release))  # a fresh cache key per test process

    @classmethod
    def train(cls, progress=None):
        for i in range(3):
            if progress:
                progress("fitting", i, 3)
            cls.release.wait(timeout=0.2 if i < 2 else 30)
        return {"trained": 1}


class QueuedSim(CounterSim):
    """Trains instantly, but waits in the training queue behind ``SlowTrainingSim``."""

    id = "queued"

    @classmethod
    def config(cls):
        return ("queued", id(SlowTrainingSim.release))
