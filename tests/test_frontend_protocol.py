"""The front end speaks protocol v1: every message type the widget sends or handles, every
error code and progress kind it names, is one that server/protocol.py defines; and no sim
module restates a fact its manifest publishes."""
from __future__ import annotations

import re
from pathlib import Path

import pytest

import sims
from server.protocol import CLIENT_TYPES, ERROR_CODES, PROGRESS_KINDS, SERVER_TYPES

JS = Path(__file__).resolve().parent.parent / "static" / "js"
SOCKET = (JS / "socket.js").read_text(encoding="utf-8")
WIDGET = (JS / "simwidget.js").read_text(encoding="utf-8")
STATE = (JS / "simstate.js").read_text(encoding="utf-8")
MODULES = {p.stem: p.read_text(encoding="utf-8") for p in (JS / "sims").glob("*.js")}


def _array(name: str, text: str) -> list[str]:
    m = re.search(rf"export const {name}\s*=\s*\[([^\]]*)\]", text)
    assert m, f"{name} must be exported as an array literal"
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


def test_every_message_the_socket_and_the_transitions_build_is_a_client_type():
    for text in (SOCKET, STATE):
        sent = _sent(text)
        assert sent, "found no outgoing messages; did the parser break?"
        assert sent <= set(CLIENT_TYPES), f"unknown client types: {sent - set(CLIENT_TYPES)}"
    assert _sent(STATE) == set(CLIENT_TYPES)   # the widget can ask for every one


def test_the_socket_can_send_every_client_type():
    assert _sent(SOCKET) == set(CLIENT_TYPES)


def test_the_widget_sends_only_what_its_transitions_return():
    """simwidget.js passes the transitions' messages to socket.send and builds none itself."""
    assert re.search(r"this\.socket\.send\(msg\)", WIDGET)
    assert not _sent(WIDGET)
    assert "new WebSocket" not in WIDGET and "new WebSocket" in SOCKET


def test_the_widget_handles_every_server_type_and_no_others():
    handled = _handled(WIDGET)
    assert handled == set(SERVER_TYPES), (
        f"missing: {set(SERVER_TYPES) - handled}, unknown: {handled - set(SERVER_TYPES)}")


def test_error_codes_and_progress_kinds_the_client_names_are_the_protocols():
    assert re.search(r'EPISODE_OVER\s*=\s*"([a-z_]+)"', STATE)[1] in ERROR_CODES
    assert re.search(r'TRAINING\s*=\s*"([a-z_]+)"', STATE)[1] in PROGRESS_KINDS
    assert set(_array("COMMAND_ERRORS", STATE)) <= set(ERROR_CODES)
    # no protocol fact is read from prose any more
    assert "episode has ended" not in STATE + WIDGET
    assert "training:\\s" not in STATE + WIDGET and "/^training" not in STATE + WIDGET


def test_evaluate_is_sent_as_a_command():
    assert re.search(r'command\(ui,\s*"evaluate"', STATE)
    assert re.search(r'type:\s*"command",\s*name,\s*args', STATE)


@pytest.mark.parametrize("sim_id", list(sims.SIMS))
def test_no_sim_module_restates_its_manifest(sim_id):
    """Buttons, state commands, evaluate's label and arguments and method names come from
    the manifest; the module only draws."""
    text = MODULES[sim_id]
    for key in ("buttons:", "stateCommands", "evaluate:", "commands:"):
        assert key not in text, f"{sim_id}.js declares {key} (the manifest owns it)"
    cls = sims.load(sim_id)
    for name, command in cls.commands.items():
        assert f'"{command.label}"' not in text, f"{sim_id}.js restates the label of {name}"
    assert cls.evaluation.label() not in text
    for label in cls.labels.values():
        assert f'"{label}"' not in text, f"{sim_id}.js restates the label {label!r}"
    assert not re.search(r"^\s*clear\(ctx, view\)", text, re.M), "the widget clears the canvas"


def test_sim_modules_exist_for_every_sim():
    assert set(MODULES) == set(sims.SIMS)
