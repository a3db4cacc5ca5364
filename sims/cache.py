"""The trained-model cache: ``<data-dir>/models/<sim>-<key>.pt``.

The key hashes the sim's training config and the source of every module its models depend on
(the sim's own, those it declares in ``Sim.sources`` and the ``sims/learn`` modules they
import), so a change to any of them retrains; anything else loads in milliseconds.
"""
from __future__ import annotations

import ast
import functools
import hashlib
import importlib
import importlib.util
import inspect
import os
import tempfile
import threading
from pathlib import Path
from typing import Any

import torch

from .base import ProgressFn, Sim, no_progress

_LEARN_DIR = Path(__file__).parent / "learn"


def source_modules(sim_cls: type[Sim]) -> list[str]:
    """The modules a sim's trained models depend on: its own, the ones it declares in
    ``sources``, and the shared learning code (``sims.learn``) that any of them imports,
    directly or through another learning module — so editing one learner retrains only the
    sims that use it."""
    roots = list(dict.fromkeys([sim_cls.__module__, *sim_cls.sources]))
    learn: set[str] = set()
    todo = list(roots)
    while todo:
        for name in _imported(todo.pop()):
            if name.startswith("sims.learn.") and name not in learn:
                learn.add(name)
                todo.append(name)
    return roots + sorted(learn)


def _imported(module: str) -> set[str]:
    """The modules (and, for ``from package import name``, the submodules) that ``module``'s
    source imports, relative imports resolved."""
    mod = importlib.import_module(module)
    package = mod.__package__ or module.rpartition(".")[0]
    out: set[str] = set()
    for node in ast.walk(ast.parse(inspect.getsource(mod))):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = importlib.util.resolve_name("." * node.level + (node.module or ""), package) \
                if node.level else (node.module or "")
            out.add(base)
            out.update(f"{base}.{a.name}" for a in node.names
                       if (_LEARN_DIR / f"{a.name}.py").exists() and base == "sims.learn")
    return out


def code_version(sim_cls: type[Sim]) -> str:
    """Hash of the source of every module in ``source_modules``."""
    h = hashlib.sha256()
    for name in source_modules(sim_cls):
        h.update(name.encode())
        h.update(inspect.getsource(importlib.import_module(name)).encode())
    return h.hexdigest()


@functools.cache  # sources don't change under a running process; /healthz asks often
def cache_key(sim_cls: type[Sim]) -> str:
    h = hashlib.sha256()
    h.update(repr(sim_cls.config()).encode())
    h.update(code_version(sim_cls).encode())
    h.update(torch.__version__.encode())
    return h.hexdigest()[:16]


class ModelCache:
    """Loads a sim's models from disk or trains them once; safe to share between threads."""

    def __init__(self, root: Path | str):
        self.root = Path(root)
        self._locks: dict[str, threading.Lock] = {}
        self._guard = threading.Lock()

    def path(self, sim_cls: type[Sim]) -> Path:
        return self.root / f"{sim_cls.id}-{cache_key(sim_cls)}.pt"

    def is_cached(self, sim_cls: type[Sim]) -> bool:
        return self.path(sim_cls).exists()

    def _lock(self, sim_id: str) -> threading.Lock:
        with self._guard:
            return self._locks.setdefault(sim_id, threading.Lock())

    def load_or_train(self, sim_cls: type[Sim], progress: ProgressFn = no_progress) -> Any:
        path = self.path(sim_cls)
        with self._lock(sim_cls.id):
            if path.exists():
                try:
                    return torch.load(path, weights_only=True)
                except Exception:  # a truncated or foreign file: retrain over it
                    path.unlink(missing_ok=True)
            models = sim_cls.train(progress)
            self.root.mkdir(parents=True, exist_ok=True)
            # write-then-rename so a crash mid-write never leaves a half file behind
            fd, tmp = tempfile.mkstemp(dir=self.root, suffix=".tmp")
            os.close(fd)
            try:
                torch.save(models, tmp)
                os.replace(tmp, path)
            finally:
                if os.path.exists(tmp):
                    os.unlink(tmp)
            # reload so a cold start and a warm start hand the sim identical objects
            return torch.load(path, weights_only=True)
