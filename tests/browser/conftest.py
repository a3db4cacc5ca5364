"""Browser fixtures: the real app served by uvicorn on a free loopback port, and headless
Chromium through Playwright's sync API. Without Chromium the browser tests skip on a
developer machine and fail under CI (browser tests never silently skip in CI)."""
from __future__ import annotations

import os
import shutil
import socket
import threading
import time
from pathlib import Path

import pytest

from tests.conftest import MODELS_DIR

CHROMIUM = Path(os.environ.get("LECTURE_CHROMIUM", "/usr/bin/chromium"))
CHROMIUM_ARGS = ["--no-sandbox", "--disable-gpu", "--disable-background-networking",
                 "--disable-component-update", "--no-first-run"]


def _unavailable(reason: str) -> None:
    if os.environ.get("CI"):
        pytest.fail(f"browser tests cannot run in CI: {reason}", pytrace=False)
    pytest.skip(reason)


@pytest.fixture(scope="session")
def live_server(tmp_path_factory):
    """Base URL of the real app (temp data dir, the shared test model cache, no grader)."""
    import uvicorn

    from server.app import create_app
    from server.settings import Settings

    data_dir = tmp_path_factory.mktemp("live-data")
    app = create_app(Settings(data_dir=data_dir, models_dir=MODELS_DIR, viser=False,
                              train_on_startup=False, start_grader=False,
                              instructor_token="instructor-secret-for-browser-tests"))
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    sock.bind(("127.0.0.1", 0))
    port = sock.getsockname()[1]
    config = uvicorn.Config(app, log_level="warning", ws_max_size=1024 * 1024, lifespan="on")
    server = uvicorn.Server(config)
    thread = threading.Thread(target=server.run, kwargs={"sockets": [sock]}, daemon=True,
                              name="live-server")
    thread.start()
    deadline = time.monotonic() + 30
    while not server.started:
        if not thread.is_alive() or time.monotonic() > deadline:
            raise RuntimeError("the live server did not start")
        time.sleep(0.05)
    yield f"http://127.0.0.1:{port}"
    server.should_exit = True
    thread.join(timeout=15)
    sock.close()


# module scope: Playwright's sync API allows one instance at a time, so a test module that
# starts its own must not overlap with this one
def launch_chromium(args: list[str]):
    """Debian's Chromium under Playwright with ``args``, closed when the generator ends; skips
    (fails under CI) when either is missing. For module-scoped fixtures: ``yield from``."""
    if not CHROMIUM.exists() and not shutil.which("chromium"):
        _unavailable(f"Chromium is not installed at {CHROMIUM} (apt-get install chromium)")
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        _unavailable("playwright is not installed (pip install playwright)")
    executable = str(CHROMIUM) if CHROMIUM.exists() else shutil.which("chromium")
    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=executable, args=args)
        yield b
        b.close()


@pytest.fixture(scope="module")
def browser():
    yield from launch_chromium(CHROMIUM_ARGS)


@pytest.fixture
def page(browser):
    """A fresh page (new context: no stored student) at 1280×800. ``page.console_errors``
    collects console errors and uncaught exceptions."""
    context = browser.new_context(viewport={"width": 1280, "height": 800})
    pg = context.new_page()
    pg.console_errors = []
    pg.on("console", lambda m: pg.console_errors.append(m.text) if m.type == "error" else None)
    pg.on("pageerror", lambda e: pg.console_errors.append(f"uncaught: {e}"))
    pg.set_default_timeout(20_000)
    yield pg
    context.close()
