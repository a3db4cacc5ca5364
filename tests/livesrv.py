"""A real server for socket tests: the app under uvicorn on a free loopback port, in a thread
of the test process (so its log records reach the test), with the shared test model cache."""
from __future__ import annotations

import logging
import socket
import threading
import time
from contextlib import contextmanager
from pathlib import Path

from tests.conftest import MODELS_DIR


class ErrorLog(logging.Handler):
    """Collects every ERROR record of the server (ours, uvicorn's, asyncio's)."""

    def __init__(self) -> None:
        super().__init__(logging.ERROR)
        self.records: list[logging.LogRecord] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.records.append(record)

    def texts(self) -> list[str]:
        return [f"{r.name}: {r.getMessage()}" for r in self.records]


@contextmanager
def live_app(data_dir: Path, **settings):
    """``(app, "127.0.0.1:port", error_log)`` while the server runs."""
    import uvicorn

    from server.app import create_app
    from server.settings import Settings

    errors = ErrorLog()
    logging.getLogger().addHandler(errors)
    app = create_app(Settings(data_dir=data_dir, models_dir=MODELS_DIR, viser=False,
                              train_on_startup=False, start_grader=False, **settings))
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    sock.bind(("127.0.0.1", 0))
    port = sock.getsockname()[1]
    server = uvicorn.Server(uvicorn.Config(app, log_level="warning", ws_max_size=1024 * 1024,
                                           lifespan="on", log_config=None))
    thread = threading.Thread(target=server.run, kwargs={"sockets": [sock]}, daemon=True,
                              name="socket-test-server")
    thread.start()
    deadline = time.monotonic() + 30
    while not server.started:
        if not thread.is_alive() or time.monotonic() > deadline:
            raise RuntimeError("the test server did not start")
        time.sleep(0.02)
    try:
        yield app, f"127.0.0.1:{port}", errors
    finally:
        server.should_exit = True
        thread.join(timeout=15)
        sock.close()
        logging.getLogger().removeHandler(errors)
