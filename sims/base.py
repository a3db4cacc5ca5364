"""The contract every simulation implements: one declaration per sim.

A sim is a plain Python object: no web framework, no sockets. It states every fact about
itself once, on its class — params, commands with their argument schemas, evaluate's
arguments, method labels, the source modules its models depend on, typed ``State`` and
``Scene`` models — and ``manifest()`` publishes them; the session runner
(``server/sessions.py``), ``GET /api/sims`` and the front end read that manifest and restate
nothing. The base class does the rest: one validation of params and command arguments, a
template ``reset`` (defaults + given params → ``start(seed)`` → first state), and command
dispatch. See docs/SIM_GUIDE.md.
"""
from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Any, Callable, ClassVar

from pydantic import BaseModel, ConfigDict, ValidationError

from .params import (EVAL_SEED, Param, ParamError, defaults, params_json_schema,
                     validate_params)

__all__ = ["Command", "CommandError", "Evaluate", "EVAL_SEED", "Param", "ParamError",
           "ProgressFn", "Sim", "StateModel", "defaults", "no_progress", "validate_params"]

#: ``progress(task, done, total, data=None)`` — report long work; ``data`` (optional, JSON-ready)
#: carries partial results that the front end may draw as they arrive.
ProgressFn = Callable[..., None]


def no_progress(task: str, done: int, total: int, data: dict | None = None) -> None:
    """A progress callback that discards everything."""


class CommandError(ValueError):
    """A command was unknown or its arguments were bad; the message is shown to the student."""


class StateModel(BaseModel):
    """Base of a sim's ``State`` and ``Scene`` models: exact keys, JSON-ready values.

    Field docstrings give shapes and units; ``manifest()`` publishes the JSON Schema."""
    model_config = ConfigDict(extra="forbid", use_attribute_docstrings=True)


class NoArgs(BaseModel):
    """A command that takes no arguments."""
    model_config = ConfigDict(extra="forbid")


@dataclass(frozen=True)
class Command:
    """A sim-specific command, handled by the sim's method ``cmd_<name>(args, progress)``.

    ``args`` is a pydantic model of its arguments (defaults filled, unknown names refused);
    with ``with_params`` any sim param may be given as well (validated as params are, the
    episode's values standing in for the ones not given). ``returns_state``: the command
    changes the live episode, so the runner pauses it first and sends a fresh ``frame`` after;
    ``then_run``: the page runs the episode once that frame is in (e.g. a fresh batch plays).
    """

    label: str
    help: str = ""
    args: type[BaseModel] = NoArgs
    with_params: bool = False
    returns_state: bool = False
    then_run: bool = False

    def spec(self, params: dict[str, Param]) -> dict:
        schema = self.args.model_json_schema()
        if self.with_params:
            schema.setdefault("properties", {}).update(params_json_schema(params)["properties"])
        return {"label": self.label, "help": self.help, "args": schema,
                "with_params": self.with_params, "returns_state": self.returns_state,
                "then_run": self.then_run}


@dataclass(frozen=True)
class Evaluate:
    """``evaluate``'s own arguments (besides every sim param and ``seed``) and its button.

    ``what`` names the run with the defaults filled in, e.g. ``"{episodes} episodes"`` gives
    the button "Run 200 episodes" and the table heading "Results over 200 episodes"."""

    args: dict[str, Param]
    what: str = "{episodes} episodes"
    verb: str = "Run"

    def label(self) -> str:
        return f"{self.verb} {self.what.format(**defaults(self.args))}"

    def spec(self) -> dict:
        what = self.what.format(**defaults(self.args))
        return {"label": self.label(), "heading": f"Results over {what}",
                "args": {k: p.schema() for k, p in self.args.items()}}


class Sim(ABC):
    """A live, seeded simulation driven one step at a time.

    Life cycle: ``models = cls.train(progress)`` (cached by the server between runs, keyed by
    ``config()`` and the source of ``sources``) → ``sim = cls(models)`` →
    ``sim.reset(params, seed)`` → ``sim.step()`` until ``sim.done``. ``state()`` and ``scene()``
    are only meaningful after ``reset``. All returned dicts are JSON-ready and validate against
    ``State`` / ``Scene``. The env code never branches on the method's *name* in a way that
    scripts the outcome: methods differ only by the learned policy they plug in.
    """

    # ---- the declaration (class attributes; see docs/SIM_GUIDE.md) ------------------------
    id: ClassVar[str]
    title: ClassVar[str]
    chapter: ClassVar[int]
    params: ClassVar[dict[str, Param]] = {}
    #: sim-specific commands; ``evaluate`` is every sim's and declared by ``evaluation``
    commands: ClassVar[dict[str, Command]] = {}
    evaluation: ClassVar[Evaluate] = Evaluate(
        {"episodes": Param("int", 100, min=1, max=2000, label="episodes")})
    #: display names of the ids a student sees: choices of params, methods in evaluate results
    labels: ClassVar[dict[str, str]] = {}
    #: modules (besides the sim's own and ``sims.learn``) whose source the models depend on
    sources: ClassVar[tuple[str, ...]] = ()
    #: a live step takes milliseconds or more (e.g. a training round): the session runner
    #: steps it on a worker thread so other sessions' frames are not held up meanwhile
    threaded_step: ClassVar[bool] = False
    #: the typed frame and scene; ``None`` only for sims that have not declared them yet
    State: ClassVar[type[StateModel] | None] = None
    Scene: ClassVar[type[StateModel] | None] = None

    # ---- models -------------------------------------------------------------------------
    @classmethod
    def config(cls) -> Any:
        """The training configuration; its repr is part of the model-cache key."""
        return None

    @classmethod
    def train(cls, progress: ProgressFn = no_progress) -> Any:
        """Train this sim's models from cold. Return a ``torch.save``-able nested dict of
        tensors / numbers / strings / lists (loaded back with ``weights_only=True``)."""
        return {}

    def __init__(self, models: Any):
        self.models = models
        #: the params of the current episode (full dict; ``reset`` replaces, ``set_params`` updates)
        self.p: dict[str, Any] = defaults(self.params)

    # ---- the manifest -------------------------------------------------------------------
    @classmethod
    def command_names(cls) -> list[str]:
        return ["evaluate", *cls.commands]

    @classmethod
    def manifest(cls) -> dict:
        """Everything the front end needs to build this sim's widget, as JSON-ready data."""
        return {
            "id": cls.id, "title": cls.title, "chapter": cls.chapter,
            "params": {k: p.schema() for k, p in cls.params.items()},
            "commands": {"evaluate": {"label": cls.evaluation.label(), "help": "",
                                      "args": params_json_schema(
                                          {**cls.evaluation.args, "seed": EVAL_SEED}),
                                      "with_params": True, "returns_state": False},
                         **{name: c.spec(cls.params) for name, c in cls.commands.items()}},
            "evaluate": cls.evaluation.spec(),
            "labels": dict(cls.labels),
            "state": cls.State.model_json_schema() if cls.State else None,
            "scene": cls.Scene.model_json_schema() if cls.Scene else None,
        }

    # ---- episode ------------------------------------------------------------------------
    def validate(self, params: dict[str, Any] | None) -> dict[str, Any]:
        """The one validation of params (all-or-nothing; raises ParamError)."""
        return validate_params(self.params, params)

    def reset(self, params: dict[str, Any] | None = None, seed: int = 0) -> dict:
        """Start an episode: defaults overlaid with ``params`` (validated), then ``start``.
        The same seed and params give the same frames. Returns the initial state."""
        self.p = {**defaults(self.params), **self.validate(params)}
        self.start(int(seed))
        return self.state()

    @abstractmethod
    def start(self, seed: int) -> None:
        """Set up a fresh episode from ``self.p`` and ``seed`` (all its randomness seeded)."""

    def set_params(self, params: dict[str, Any] | None) -> dict[str, Any]:
        """Validate and apply params to the running episode (sliders move live)."""
        changes = self.validate(params)
        self.p.update(changes)
        self.on_params(changes)
        return changes

    def on_params(self, changes: dict[str, Any]) -> None:  # noqa: B027 - optional hook, no-op by default
        """Hook after ``set_params`` (e.g. switch the driving policy where the car is)."""

    @abstractmethod
    def scene(self) -> dict:
        """Static geometry sent once in ``ready`` (road centre line, band width, ...)."""

    @abstractmethod
    def step(self) -> dict:
        """Advance one step and return the new state."""

    @abstractmethod
    def state(self) -> dict:
        """The current JSON-ready snapshot."""

    @property
    @abstractmethod
    def done(self) -> bool:
        """True when the episode has ended."""

    def summary(self) -> dict:
        """The ``done`` summary of the episode."""
        return {}

    # ---- commands -----------------------------------------------------------------------
    def command(self, name: str, args: dict[str, Any] | None,
                progress: ProgressFn = no_progress) -> dict:
        """Validate a command's arguments once and run it; returns its ``result`` data."""
        if name == "evaluate":
            return self.evaluate(**self.evaluate_arguments(args), progress=progress)
        spec = self.commands.get(name)
        if spec is None:
            raise CommandError(f"unknown command {name!r}; this sim knows {self.command_names()}")
        return getattr(self, f"cmd_{name}")(self.command_arguments(name, args), progress)

    def command_arguments(self, name: str, args: dict[str, Any] | None) -> dict[str, Any]:
        """A command's arguments, validated and with defaults (the episode's params for the
        params a ``with_params`` command was not given)."""
        spec = self.commands[name]
        args = dict(args or {})
        given: dict[str, Any] = {}
        if spec.with_params:
            mine = {k: args.pop(k) for k in list(args) if k in self.params}
            try:
                given = {**self.p, **self.validate(mine)}
            except ParamError as e:
                raise CommandError(str(e)) from e
        try:
            parsed = spec.args.model_validate(args)
        except ValidationError as e:
            first = e.errors()[0]
            where = ".".join(str(p) for p in first.get("loc", ()))
            if first.get("type") == "extra_forbidden":
                known = sorted([*spec.args.model_fields, *(self.params if spec.with_params else ())])
                raise CommandError(f"{name} does not take {where!r}; it takes {known}") from None
            raise CommandError(f"{name}: {where}: {first.get('msg')}" if where
                               else f"{name}: {first.get('msg')}") from None
        return {**given, **parsed.model_dump()}

    def evaluate_arguments(self, args: dict[str, Any] | None) -> dict[str, Any]:
        """Validate ``evaluate``'s args: any sim param, the sim's evaluate args and ``seed``."""
        extra = {**self.evaluation.args, "seed": EVAL_SEED}
        try:
            given = validate_params(self.params, args, extra)
        except ParamError as e:
            raise CommandError(str(e)) from e
        return {**defaults(self.params), **defaults(extra), **given}

    @abstractmethod
    def evaluate(self, *, progress: ProgressFn = no_progress, **kwargs: Any) -> dict:
        """Run many seeded episodes without streaming; return the metrics of SPEC §6."""
