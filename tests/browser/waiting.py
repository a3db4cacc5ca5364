"""Waiting for a page condition without ``page.wait_for_function``.

Playwright checks a ``wait_for_function`` predicate once from outside the page and then polls it
inside the page through ``eval``, which the pages' Content-Security-Policy (``script-src 'self'``)
refuses: the wait fails whenever the condition does not already hold on the first check. Here
the test process polls with ``page.evaluate``, which the policy does not govern."""
from __future__ import annotations

import time

POLL_MS = 50


def wait_until(page, expression: str, arg=None, *, timeout: float = 30_000):
    """Evaluates ``expression`` (a JavaScript function of ``arg``) until it returns a truthy value
    and returns that value; raises ``TimeoutError`` after ``timeout`` milliseconds."""
    deadline = time.monotonic() + timeout / 1000
    while True:
        value = page.evaluate(expression, arg)
        if value:
            return value
        if time.monotonic() > deadline:
            raise TimeoutError(f"after {timeout:.0f} ms the page still answers {value!r} to "
                               f"{expression}")
        page.wait_for_timeout(POLL_MS)
