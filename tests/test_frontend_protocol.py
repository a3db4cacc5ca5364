"""The front end speaks protocol v1: every message type static/js/socket.js and
static/js/simwidget.js send or handle is one that server/protocol.py defines."""
from __future__ import annotations

import re
from pathlib import Path

from server.protocol import CLIENT_TYPES, SERVER_TYPES

JS = Path(__file__).resolve().parent.parent / "static" / "js"
SOCKET = (JS / "socket.js").read_text(encoding="utf-8")
WIDGET = (JS / "simwidget.js").read_text(encoding="utf-8")


def _array(name: str, text: str) -> list[str]:
    m = re.search(rf"export const {name}\s*=\s*\[([^\]]*)\]", text)
    assert m, f"socket.js must export {name} as an array literal"
    return re.findall(r'"([a-z_]+)"', m.group(1))


def _sent(text: str) -> set[str]:
    """Message types built as object literals: {type: "run", ...}."""
    return set(re.findall(r'\btype\s*:\s*"([a-z_]+)"', text))


def _handled(text: str) -> set[str]:
    """Server messages a handler is registered for: .on("frame", ...)."""
    return set(re.findall(r'\.on\(\s*"([a-z_]+)"', text))


def test_socket_declares_exactly_the_protocol_types():
    assert _array("CLIENT_TYPES", SOCKET) == list(CLIENT_TYPES)
    assert _array("SERVER_TYPES", SOCKET) == list(SERVER_TYPES)


#: SimSocket methods that are not protocol messages
SOCKET_PLUMBING = {"connect", "close", "clearQueue", "on", "send"}


def test_every_message_the_socket_sends_is_a_client_type():
    sent = _sent(SOCKET)
    assert sent, "found no outgoing messages; did the parser break?"
    assert sent <= set(CLIENT_TYPES), f"unknown client types: {sent - set(CLIENT_TYPES)}"


def test_the_widget_sends_through_socket_methods_named_for_client_types():
    """The widget calls socket.run(), socket.set(...) …: each is a v1 client message."""
    called = set(re.findall(r"this\.socket\.(\w+)\(", WIDGET))
    messages = called - SOCKET_PLUMBING
    assert {"reset", "run", "pause", "step", "set", "command"} <= called
    assert messages <= set(CLIENT_TYPES), f"not protocol messages: {messages - set(CLIENT_TYPES)}"
    for name in messages:  # and each method builds the message of its own name
        assert re.search(rf'{name}\([^)]*\)\s*{{[^\n]*type: "{name}"', SOCKET) or \
            re.search(rf'{name}\(.*\n\s*const msg = {{ type: "{name}" }}', SOCKET), name


def test_the_socket_can_send_every_client_type():
    assert _sent(SOCKET) == set(CLIENT_TYPES)


def test_the_widget_handles_every_server_type_and_no_others():
    handled = _handled(WIDGET)
    assert handled == set(SERVER_TYPES), (
        f"missing: {set(SERVER_TYPES) - handled}, unknown: {handled - set(SERVER_TYPES)}")


def test_the_widget_sends_only_through_the_socket_module():
    """One module owns the socket: the widget never opens a WebSocket itself."""
    assert "new WebSocket" not in WIDGET
    assert "new WebSocket" in SOCKET


def test_evaluate_is_sent_as_a_command():
    assert re.search(r'doCommand\(\s*"evaluate"', WIDGET)
    assert re.search(r'type:\s*"command",\s*name,\s*args', SOCKET)
