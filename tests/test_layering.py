"""The layering rule (docs/CONTRIBUTING.md): labs → server → sims. ``sims/`` is plain Python
(no web framework, nothing from ``server``); ``server/grader/`` stands alone (nothing from the
rest of the server), so the sandbox can be read and reviewed on its own. And no module grows
past 500 lines."""
from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
WEB = ("fastapi", "starlette", "uvicorn", "sqlalchemy")


def imports(path: Path) -> set[str]:
    """Every module a file imports, relative imports resolved against its package."""
    package = ".".join(path.relative_to(ROOT).with_suffix("").parts[:-1])
    out = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            parts = package.split(".")
            base = parts[:len(parts) - node.level + 1] if node.level else []
            if node.module:
                out.add(".".join(base + [node.module]))
            else:  # from . import protocol: each name is a module of the package
                out.update(".".join(base + [a.name]) for a in node.names)
    return out


def _files(*dirs: str, ext: str = "py") -> list[Path]:
    return sorted(p for d in dirs for p in (ROOT / d).rglob(f"*.{ext}"))


def _under(module: str, prefix: str) -> bool:
    return module == prefix or module.startswith(prefix + ".")


@pytest.mark.parametrize("path", _files("sims"), ids=lambda p: str(p.relative_to(ROOT)))
def test_sims_import_nothing_from_the_server_or_the_web(path):
    bad = {m for m in imports(path) if _under(m, "server") or any(_under(m, w) for w in WEB)}
    assert not bad, f"{path.relative_to(ROOT)} imports {sorted(bad)}"


@pytest.mark.parametrize("path", _files("server/grader"), ids=lambda p: str(p.relative_to(ROOT)))
def test_the_grader_imports_nothing_from_the_rest_of_the_server(path):
    bad = {m for m in imports(path) if _under(m, "server") and not _under(m, "server.grader")}
    bad |= {m for m in imports(path) if any(_under(m, w) for w in WEB) or _under(m, "sims")}
    assert not bad, f"{path.relative_to(ROOT)} imports {sorted(bad)}"


def test_the_import_resolver_sees_relative_imports():
    assert "server.protocol" in imports(ROOT / "server" / "sessions.py")
    assert "sims.base" in imports(ROOT / "sims" / "road.py")


#: every module of the product: the server, the sims, the labs and the widgets
MODULES = [*_files("server"), *_files("sims"), *_files("labs"), *_files("static/js", ext="js")]


@pytest.mark.parametrize("path", MODULES, ids=lambda p: str(p.relative_to(ROOT)))
def test_no_module_is_over_500_lines(path):
    lines = path.read_text(encoding="utf-8").count("\n")
    assert lines <= 500, f"{path.relative_to(ROOT)} has {lines} lines; split it along a seam"
