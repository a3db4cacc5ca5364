"""The example sim of docs/SIM_GUIDE.md, loaded from the guide itself (so the guide's code is
the code that is tested)."""
from __future__ import annotations

import importlib.util
import re
import sys
from pathlib import Path

GUIDE = Path(__file__).resolve().parent.parent / "docs" / "SIM_GUIDE.md"


def block(first_line: str) -> str:
    """The fenced code block of the guide whose first line is ``first_line``."""
    for code in re.findall(r"```\w*\n(.*?)```", GUIDE.read_text(encoding="utf-8"), re.S):
        if code.splitlines()[0].strip() == first_line:
            return code
    raise LookupError(f"docs/SIM_GUIDE.md has no code block starting {first_line!r}")


def python_source() -> str:
    return block("# sims/hold.py")


def js_source() -> str:
    return block("// static/js/sims/hold.js")


def load_sim(directory: Path):
    """Write the guide's sim to ``directory/hold.py`` and import it as ``sims.hold``."""
    path = directory / "hold.py"
    path.write_text(python_source(), encoding="utf-8")
    spec = importlib.util.spec_from_file_location("sims.hold", path)
    module = importlib.util.module_from_spec(spec)
    sys.modules["sims.hold"] = module
    spec.loader.exec_module(module)
    return path, module.HoldSim


def unload() -> None:
    sys.modules.pop("sims.hold", None)
