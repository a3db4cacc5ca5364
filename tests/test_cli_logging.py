"""`lecture serve` without the access log keeps each WebSocket's opening lines out of it too."""
from __future__ import annotations

import inspect
import logging

import websockets.server
from uvicorn.protocols.websockets import websockets_sansio_impl

from server.cli import _QuietSockets


def record(msg: str, *args) -> logging.LogRecord:
    return logging.LogRecord("uvicorn.error", logging.INFO, "", 0, msg, args, None)


def test_the_two_lines_of_a_socket_opening_are_dropped_and_nothing_else():
    quiet = _QuietSockets()
    assert not quiet.filter(record('%s - "WebSocket %s" [accepted]', "127.0.0.1:5000", "/ws/sims/road"))
    assert not quiet.filter(record("connection open"))
    assert quiet.filter(record("Application startup complete."))
    assert quiet.filter(record("Exception in ASGI application\n"))


def test_the_lines_filtered_are_the_ones_the_installed_servers_write():
    # an upgrade that rewords them would make the filter silently useless: noticed here
    assert '\'%s - "WebSocket %s" [accepted]\'' in inspect.getsource(websockets_sansio_impl)
    assert 'self.logger.info("connection open")' in inspect.getsource(websockets.server)
