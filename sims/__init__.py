"""The chapter simulations. ``registry()`` maps sim id → Sim class (imported lazily)."""
from __future__ import annotations

import importlib
from functools import cache

from .base import Sim

#: sim id → "module:Class". One line per sim; the order is the chapters' order.
SIMS: dict[str, str] = {
    "road": "sims.road:RoadSim",
    "bounds": "sims.bounds:BoundsSim",
    "rock": "sims.rock:RockSim",
    "wind": "sims.wind:WindSim",
    "gail": "sims.gail:GailSim",
    "denoise": "sims.denoise:DenoiseSim",
    "bench": "sims.bench:BenchSim",
}


@cache
def load(sim_id: str) -> type[Sim]:
    """The Sim class for an id (KeyError if unknown, ImportError if not built yet)."""
    module, _, cls = SIMS[sim_id].partition(":")
    return getattr(importlib.import_module(module), cls)


def all_sims() -> dict[str, type[Sim]]:
    """Every sim, in chapter order (an import error in one is an error here)."""
    return {sim_id: load(sim_id) for sim_id in SIMS}
