"""``lecture grade LAB_ID FILE [--format text|json|gradescope]`` — grade a file locally.

The same sandbox as the server. Exit status: 0 when the file was graded (whatever the score,
including code that fails to run), 2 on a usage error (unknown lab, unreadable or oversized
file), 3 when the sandbox is unavailable.
"""
from __future__ import annotations

import json
import os
import sys
from typing import TextIO

from server.grader.limits import Limits
from server.grader.protocol import safe_text
from server.labs.driver import grade, limits_of
from server.labs.models import LabResult
from server.labs.registry import registry

FORMATS = ("text", "json", "gradescope")
EXIT_GRADED, EXIT_USAGE, EXIT_SANDBOX = 0, 2, 3


def gradescope(result: LabResult) -> dict:
    """Gradescope's autograder ``results.json`` fields."""
    summary = f"{result.lab_id}: {result.score:g} / {result.max_score:g}"
    if result.message:
        summary += f" — {result.message}"
    return {
        "score": result.score,
        "max_score": result.max_score,
        "execution_time": result.execution_time,
        "output": summary,
        "output_format": "text",
        "visibility": "visible",
        "stdout_visibility": "hidden",
        "tests": [{"name": t.name, "score": t.score, "max_score": t.max_score,
                   "output": t.output, "visibility": t.visibility} for t in result.tests],
        "extra_data": {"status": result.status, "submission_id": result.id},
    }


def as_text(result: LabResult) -> str:
    """For a terminal: every text field escaped, so no result can move the cursor, clear the
    screen or reorder what is shown (a forged "10 / 10")."""
    lines = [f"{safe_text(result.lab_id)}: {result.status}, {result.score:g} / "
             f"{result.max_score:g} ({result.execution_time:.2f} s)"]
    if result.message:
        lines.append(safe_text(result.message))
    for t in result.tests:
        mark = "PASS" if t.score >= t.max_score else ("PART" if t.score > 0 else "FAIL")
        lines.append(f"  [{mark}] {safe_text(t.name)} ({t.score:g}/{t.max_score:g})")
        lines.append(f"         {safe_text(t.output)}")
    return "\n".join(lines)


def _dev_mode() -> bool:
    return os.environ.get("LECTURE_DEV_GRADER", "").lower() in ("1", "true", "yes")


def grade_file(lab_id: str, path: str, fmt: str = "text", *, out: TextIO | None = None,
               err: TextIO | None = None, runner=None) -> int:
    """Grade ``path`` for ``lab_id`` and print the result in ``fmt``; returns the exit code.

    ``runner`` (for tests) replaces the sandbox; by default a Grader is started and stopped.
    The development flag is the environment variable LECTURE_DEV_GRADER=1 (logged loudly).
    """
    out, err = out or sys.stdout, err or sys.stderr
    if fmt not in FORMATS:
        print(f"unknown format {fmt!r}; use one of {', '.join(FORMATS)}", file=err)
        return EXIT_USAGE
    lab = registry().get(lab_id)
    if lab is None:
        known = ", ".join(l.id for l in registry().all())
        print(f"unknown lab {lab_id!r}; the labs are {known}", file=err)
        return EXIT_USAGE
    limits = limits_of(runner) if runner is not None else Limits()
    try:
        with open(path, "rb") as f:
            raw = f.read(limits.code_bytes + 1)
    except OSError as e:
        print(f"cannot read {path}: {e.strerror}", file=err)
        return EXIT_USAGE
    try:
        # a file cut at the size limit may end inside a character: the size is the problem
        code = raw.decode("utf-8", "replace" if len(raw) > limits.code_bytes else "strict")
    except UnicodeDecodeError:
        print(f"{path} is not UTF-8 text", file=err)
        return EXIT_USAGE
    problem = limits.code_problem(code)
    if problem:
        print(f"{path}: {problem}", file=err)
        return EXIT_USAGE

    from server.grader import Grader, SandboxUnavailable

    own = runner is None
    if own:
        runner = Grader(limits=limits, dev_mode=_dev_mode())
        runner.start()
    try:
        if own and not runner.status()["available"]:
            print(f"the sandbox is unavailable: {runner.status()['reason']}", file=err)
            return EXIT_SANDBOX
        try:
            result = grade(lab, code, runner)
        except SandboxUnavailable as e:
            print(f"the sandbox is unavailable: {e}", file=err)
            return EXIT_SANDBOX
    finally:
        if own:
            runner.stop()
    if fmt == "text":
        print(as_text(result), file=out)
    elif fmt == "json":
        print(result.model_dump_json(indent=2), file=out)
    else:
        print(json.dumps(gradescope(result), indent=2), file=out)
    return EXIT_GRADED
