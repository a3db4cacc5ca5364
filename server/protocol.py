"""The simulation WebSocket protocol, version 1 (SPEC §5) — the one source of truth.

Every message is a pydantic model tagged by ``type``; the server parses client messages
with ``parse_client`` and builds server messages from these classes; the tests use the same
classes, and a test checks the front end's message names against them.
"""
from __future__ import annotations

from typing import Annotated, Any, Final, Literal, Union

from pydantic import BaseModel, ConfigDict, Field, TypeAdapter, ValidationError
from pydantic_core import to_json

PROTOCOL_VERSION: Final = 1
#: a client text frame over this many bytes closes the socket with 1009
MAX_MESSAGE_BYTES = 64 * 1024
#: a client sending more than this many messages in one second is cut off (1008)
MAX_MESSAGES_PER_SECOND = 200
MAX_FPS = 240.0
DEFAULT_FPS = 30.0

#: ``episode_over``: ``run`` or ``step`` after the episode ended (send ``reset``). Added to v1
#: additively: before it, the same refusal came as ``bad_message`` with the same message text.
ErrorCode = Literal["bad_message", "bad_params", "unknown_command", "busy", "rate_limited",
                    "too_large", "episode_over"]
ERROR_CODES: tuple[str, ...] = ErrorCode.__args__  # type: ignore[attr-defined]
#: what a ``progress`` message reports: model training before ``ready``, or a running command
ProgressKind = Literal["training", "command"]
PROGRESS_KINDS: tuple[str, ...] = ProgressKind.__args__  # type: ignore[attr-defined]


class _Msg(BaseModel):
    model_config = ConfigDict(extra="forbid")


# ---- client → server ------------------------------------------------------------------------

class Reset(_Msg):
    """Start a new episode; answered by the initial ``frame``."""
    type: Literal["reset"]
    params: dict[str, Any] | None = None
    seed: Annotated[int, Field(ge=0, lt=2**32)] | None = None


class Run(_Msg):
    """Stream frames at ``fps`` (0 = as fast as possible) until ``done`` or ``pause``."""
    type: Literal["run"]
    fps: Annotated[float, Field(ge=0, le=MAX_FPS, allow_inf_nan=False)] = DEFAULT_FPS


class Pause(_Msg):
    type: Literal["pause"]


class Step(_Msg):
    """Advance exactly one step; answered by one ``frame``."""
    type: Literal["step"]


class Set(_Msg):
    """Change params of the running episode (validated; all-or-nothing)."""
    type: Literal["set"]
    params: dict[str, Any]


class Command(_Msg):
    """A sim-specific action (``evaluate`` on every sim); answered by ``result``."""
    type: Literal["command"]
    name: Annotated[str, Field(max_length=64)]
    args: dict[str, Any] = Field(default_factory=dict)


ClientMessage = Annotated[Union[Reset, Run, Pause, Step, Set, Command], Field(discriminator="type")]
_client_adapter: TypeAdapter[ClientMessage] = TypeAdapter(ClientMessage)


class BadMessage(ValueError):
    """A client message that is not valid protocol; ``str()`` says what is wrong."""


def parse_client(text: str) -> Reset | Run | Pause | Step | Set | Command:
    """Parse one client text frame or raise BadMessage with a readable reason."""
    try:
        return _client_adapter.validate_json(text)
    except ValidationError as e:
        first = e.errors()[0]
        where = ".".join(str(p) for p in first.get("loc", ()))
        if first.get("type") == "json_invalid":
            raise BadMessage(f"not valid JSON: {first.get('msg')}") from None
        if first.get("type") == "union_tag_invalid" or first.get("type") == "union_tag_not_found":
            raise BadMessage("unknown or missing message type; expected one of "
                             "reset, run, pause, step, set, command") from None
        raise BadMessage(f"{where}: {first.get('msg')}" if where else first.get("msg")) from None


# ---- server → client ------------------------------------------------------------------------

class ParamSchema(_Msg):
    type: Literal["float", "int", "choice", "bool"]
    default: Any
    min: float | None = None
    max: float | None = None
    choices: list[str] | None = None
    label: str | None = None
    help: str | None = None


class CommandSpec(_Msg):
    """One command a sim's socket answers (``evaluate`` included)."""
    label: str
    """the button's text"""
    help: str = ""
    args: dict[str, Any]
    """JSON Schema (an object) of the arguments; every one has a default"""
    with_params: bool = False
    """the sim's params may be given too (the episode's values stand in for the others)"""
    returns_state: bool = False
    """the command changes the live episode: it is paused, and a fresh ``frame`` follows"""
    then_run: bool = False
    """the page runs the episode after the command's fresh ``frame`` (a state command only)"""
    server: bool = False
    """handled by the server rather than the sim (e.g. a 3-D view)"""


class EvaluateSpec(_Msg):
    label: str
    """the evaluate button's text, e.g. "Run 200 episodes" """
    heading: str
    """the results table's heading, e.g. "Results over 200 episodes" """
    args: dict[str, ParamSchema]
    """evaluate's own arguments besides the sim's params and ``seed``"""


class SimManifest(_Msg):
    """Everything a sim declares about itself (``Sim.manifest()``), published by ``ready``
    and ``GET /api/sims``; the front end builds the widget from it and restates nothing."""
    id: str
    title: str
    chapter: int
    params: dict[str, ParamSchema]
    commands: dict[str, CommandSpec]
    """command name → spec, in button order; ``evaluate`` first"""
    evaluate: EvaluateSpec
    labels: dict[str, str]
    """display names of ids (param choices, methods in evaluate results)"""
    state: dict[str, Any] | None
    """JSON Schema of every ``frame.state``"""
    scene: dict[str, Any] | None
    """JSON Schema of ``ready.scene``"""


class Ready(_Msg):
    """First message on connect: the sim's params, their schema, commands and static scene,
    and (added to v1) the whole manifest."""
    type: Literal["ready"] = "ready"
    protocol: Literal[1] = PROTOCOL_VERSION
    sim: str
    params: dict[str, Any]
    schema_: dict[str, ParamSchema] = Field(alias="schema")
    commands: list[str]
    scene: dict[str, Any]
    manifest: SimManifest | None = None

    model_config = ConfigDict(extra="forbid", populate_by_name=True)


#: how a socket's frames are encoded, chosen by the client when it connects
#: (``/ws/sims/{id}?frames=delta``): ``full`` (v1: every frame carries the whole ``state``) or
#: ``delta`` (added to v1): after a full frame, a frame carries only what changed — see ``Frame``
FrameEncoding = Literal["full", "delta"]
FRAME_ENCODINGS: tuple[str, ...] = FrameEncoding.__args__  # type: ignore[attr-defined]


class Frame(_Msg):
    """One step of the episode: ``state`` is the sim's JSON snapshot.

    On a ``delta`` socket a frame either carries the whole ``state`` (the first of an episode,
    and after a command), or is a delta on the frame before it: ``changes`` holds the keys
    whose value changed (the others are as before), and ``append`` the lists that grew by
    items at their end, as those new items only (a trail is sent a point at a time).
    ``apply_frame`` (and ``applyFrame`` in static/js/simstate.js) rebuilds the state."""
    type: Literal["frame"] = "frame"
    step: int
    state: dict[str, Any] | None = None
    changes: dict[str, Any] | None = None
    append: dict[str, list[Any]] | None = None


def frame_text(step: int, state: dict[str, Any] | None = None, **delta: Any) -> str:
    """``dump(Frame(step=..., state=... or changes/append=...))`` without building the model:
    the same text (a test checks it) at a fraction of the cost — a frame leaves 6000 times a
    second under a class."""
    msg: dict[str, Any] = {"type": "frame", "step": step}
    if state is not None:
        msg["state"] = state
    msg.update((k, v) for k, v in delta.items() if v is not None)
    return to_json(msg).decode()


_wire: dict[int, tuple[dict, dict]] = {}


def wire_manifest(manifest: dict) -> dict:
    """A manifest as ``SimManifest`` publishes it (defaults filled, None left out), worked
    out once per manifest object (``manifest_with`` keeps one per sim)."""
    held = _wire.get(id(manifest))
    if held is None or held[0] is not manifest:
        held = _wire[id(manifest)] = (manifest, SimManifest.model_validate(manifest).model_dump(
            mode="json", exclude_none=True))
    return held[1]


def ready_text(sim: str, params: dict, schema: dict, commands: list[str], scene: dict,
               manifest: dict) -> str:
    """``dump(Ready(...))`` of a manifest already valid (``Sim.manifest()``), without
    validating it again for every socket: the same text (a test checks it for every sim)."""
    return to_json({"type": "ready", "protocol": PROTOCOL_VERSION, "sim": sim,
                    "params": params, "schema": schema, "commands": commands, "scene": scene,
                    "manifest": manifest}, exclude_none=True).decode()


def frame_delta(prev: dict[str, Any] | None, state: dict[str, Any]) -> dict[str, Any] | None:
    """``{"changes": ..., "append": ...}`` that turn ``prev`` into ``state``, or None when only
    a full frame can (no previous state, or a key left). ``prev`` must be a copy (``snapshot``):
    a sim may return the same list object, grown, every step."""
    if prev is None or prev.keys() - state.keys():
        return None
    # every frame of every socket passes here: one comprehension over the keys, then the
    # changed lists only (unchanged: equal and of the same type — 1 == 1.0 == True)
    changes: dict[str, Any] = {key: value for key, value in state.items()
                               if (old := prev.get(key, _MISSING)) != value
                               or type(old) is not type(value)}
    append: dict[str, list[Any]] = {}
    for key in [k for k, v in changes.items() if type(v) is list]:
        value, old = changes[key], prev.get(key)
        if type(old) is list and 0 < len(old) < len(value) and value[:len(old)] == old:
            append[key] = value[len(old):]
            del changes[key]
    return {"changes": changes, "append": append}


def snapshot(state: dict[str, Any]) -> dict[str, Any]:
    """A copy of a state that later steps cannot change (lists copied one level deep)."""
    return {k: v.copy() if type(v) is list else v for k, v in state.items()}


def apply_frame(prev: dict[str, Any] | None, frame: dict[str, Any]) -> dict[str, Any]:
    """The state a received ``frame`` message stands for, given the state before it."""
    if frame.get("state") is not None:
        return frame["state"]
    if prev is None:
        raise BadMessage("a delta frame arrived before any full frame")
    state = {**prev, **(frame.get("changes") or {})}
    for key, items in (frame.get("append") or {}).items():
        state[key] = [*prev[key], *items]
    return state


_MISSING = object()


class Done(_Msg):
    """The episode (or a command's run) ended."""
    type: Literal["done"] = "done"
    summary: dict[str, Any]


class Progress(_Msg):
    """Long work under way (training, evaluation); ``data`` may carry partial results.

    Added to v1: ``kind`` says whether models are training (before ``ready``) or a command
    runs, and ``command`` names that command."""
    type: Literal["progress"] = "progress"
    task: str
    done: int
    total: int
    data: dict[str, Any] | None = None
    kind: ProgressKind | None = None
    command: str | None = None


class Result(_Msg):
    """The answer to a ``command``."""
    type: Literal["result"] = "result"
    name: str
    data: dict[str, Any]


class Error(_Msg):
    """Something the client sent was refused; the socket stays open unless it says so."""
    type: Literal["error"] = "error"
    code: ErrorCode
    message: str


ServerMessage = Annotated[Union[Ready, Frame, Done, Progress, Result, Error],
                          Field(discriminator="type")]
server_adapter: TypeAdapter[ServerMessage] = TypeAdapter(ServerMessage)

CLIENT_TYPES = ("reset", "run", "pause", "step", "set", "command")
SERVER_TYPES = ("ready", "frame", "done", "progress", "result", "error")


def dump(msg: _Msg) -> str:
    """Serialise a server message to the JSON text sent on the wire."""
    return msg.model_dump_json(by_alias=True, exclude_none=True)
