"""The labs on disk: ``labs/<id>/{instructions.md, starter.py, reference.py, tests.py}``.

``tests.py`` and ``reference.py`` are trusted modules imported here, in the server process,
and nowhere else; the public view of a lab (:meth:`Lab.public`) carries only the title,
chapter, instructions and starter code.
"""
from __future__ import annotations

import importlib.util
import threading
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from types import ModuleType

from server.labs.harness import HiddenTest

LABS_DIR = Path(__file__).resolve().parents[2] / "labs"
LAB_IDS = ("dagger-aggregate", "mean-vs-mode", "gail-reward")


def _load_module(path: Path, name: str) -> ModuleType:
    spec = importlib.util.spec_from_file_location(name, path)
    if spec is None or spec.loader is None:
        raise ImportError(f"cannot load {path}")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@dataclass(frozen=True)
class Lab:
    id: str
    directory: Path

    @cached_property
    def _hidden(self) -> ModuleType:
        return _load_module(self.directory / "tests.py", f"_lab_tests_{self.id.replace('-', '_')}")

    @cached_property
    def reference(self) -> ModuleType:
        return _load_module(self.directory / "reference.py", f"_lab_ref_{self.id.replace('-', '_')}")

    @property
    def title(self) -> str:
        return self._hidden.TITLE

    @property
    def chapter(self) -> int:
        return int(self._hidden.CHAPTER)

    @property
    def functions(self) -> list[str]:
        return list(self._hidden.FUNCTIONS)

    @property
    def tests(self) -> list[HiddenTest]:
        return self._hidden.suite.tests

    @property
    def max_score(self) -> float:
        return self._hidden.suite.max_score

    @cached_property
    def instructions(self) -> str:
        return (self.directory / "instructions.md").read_text(encoding="utf-8")

    @cached_property
    def starter_code(self) -> str:
        return (self.directory / "starter.py").read_text(encoding="utf-8")

    def summary(self) -> dict:
        return {"id": self.id, "title": self.title, "chapter": self.chapter,
                "max_score": self.max_score}

    def public(self) -> dict:
        """What ``GET /api/labs/{id}`` shows: never the reference or the hidden tests."""
        return {**self.summary(), "instructions": self.instructions,
                "starter_code": self.starter_code, "functions": self.functions}


class Registry:
    def __init__(self, labs_dir: Path = LABS_DIR, ids: tuple[str, ...] = LAB_IDS):
        self._labs = {lab_id: Lab(lab_id, labs_dir / lab_id) for lab_id in ids}

    def get(self, lab_id: str) -> Lab | None:
        return self._labs.get(lab_id)

    def all(self) -> list[Lab]:
        return list(self._labs.values())

    def load_all(self) -> None:
        """Import every lab's hidden tests and reference now (fail fast at start-up)."""
        for lab in self._labs.values():
            _ = lab.tests, lab.reference, lab.instructions, lab.starter_code  # each loads lazily


_default: Registry | None = None
_lock = threading.Lock()


def loaded_registry() -> Registry | None:
    """The process-wide registry if it is loaded already (never blocks on loading it)."""
    return _default


def registry() -> Registry:
    """The process-wide registry (loaded lazily, after the grader's zygote exists)."""
    global _default
    with _lock:
        if _default is None:
            _default = Registry()
            _default.load_all()
        return _default
