"""The chapter simulations. ``SIMS`` maps sim id → "module:Class", found by reading the
modules of this package: a ``class X(Sim)`` with ``id = "..."`` and ``chapter = N`` is a sim,
so adding one is adding its file (docs/SIM_GUIDE.md). ``load`` imports one lazily."""
from __future__ import annotations

import ast
import importlib
from functools import cache
from pathlib import Path
from typing import Any

from .base import Sim

_HERE = Path(__file__).parent


def _declared(path: Path) -> list[tuple[int, str, str]]:
    """(chapter, id, Class) of each Sim subclass declared in one module, read without
    importing it."""
    out = []
    for node in ast.parse(path.read_text(encoding="utf-8")).body:
        if not (isinstance(node, ast.ClassDef)
                and any(isinstance(b, ast.Name) and b.id == "Sim" for b in node.bases)):
            continue
        attrs: dict[str, Any] = {}
        for stmt in node.body:
            targets = stmt.targets if isinstance(stmt, ast.Assign) else \
                [stmt.target] if isinstance(stmt, ast.AnnAssign) else []
            value = getattr(stmt, "value", None)
            if isinstance(value, ast.Constant):
                attrs.update({t.id: value.value for t in targets if isinstance(t, ast.Name)})
        if isinstance(attrs.get("id"), str) and isinstance(attrs.get("chapter"), int):
            out.append((attrs["chapter"], attrs["id"], node.name))
    return out


def _discover() -> dict[str, str]:
    found = sorted((chapter, sim_id, f"sims.{path.stem}:{cls}")
                   for path in _HERE.glob("*.py") if not path.stem.startswith("_")
                   for chapter, sim_id, cls in _declared(path))
    return {sim_id: target for _, sim_id, target in found}


#: sim id → "module:Class", in the chapters' order
SIMS: dict[str, str] = _discover()


@cache
def load(sim_id: str) -> type[Sim]:
    """The Sim class for an id (KeyError if unknown, ImportError if not built yet)."""
    module, _, cls = SIMS[sim_id].partition(":")
    return getattr(importlib.import_module(module), cls)


def all_sims() -> dict[str, type[Sim]]:
    """Every sim, in chapter order (an import error in one is an error here)."""
    return {sim_id: load(sim_id) for sim_id in SIMS}
