"""The contract every simulation implements, and the typed parameter schema.

A sim is a plain Python object: no web framework, no sockets. The session runner in
``server/sessions.py`` drives it; ``evaluate`` and the tests call it directly.
"""
from __future__ import annotations

import math
from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Any, Callable, ClassVar

#: ``progress(task, done, total, data=None)`` — report long work; ``data`` (optional, JSON-ready)
#: carries partial results that the front end may draw as they arrive.
ProgressFn = Callable[..., None]


def no_progress(task: str, done: int, total: int, data: dict | None = None) -> None:
    """A progress callback that discards everything."""


class ParamError(ValueError):
    """A parameter value was rejected; the message is shown to the student."""


class CommandError(ValueError):
    """A command was unknown or its arguments were bad; the message is shown to the student."""


@dataclass(frozen=True)
class Param:
    """One tunable parameter of a sim, as shown in its schema and validated on every change."""

    type: str  # "float" | "int" | "choice" | "bool"
    default: Any
    min: float | None = None
    max: float | None = None
    choices: tuple[str, ...] | None = None
    label: str = ""
    #: free-text unit/help shown beside the control
    help: str = ""

    def schema(self) -> dict:
        out: dict[str, Any] = {"type": self.type, "default": self.default}
        if self.min is not None:
            out["min"] = self.min
        if self.max is not None:
            out["max"] = self.max
        if self.choices is not None:
            out["choices"] = list(self.choices)
        if self.label:
            out["label"] = self.label
        if self.help:
            out["help"] = self.help
        return out

    def validate(self, name: str, value: Any) -> Any:
        """Return the value coerced to this parameter's type, or raise ParamError."""
        if self.type == "choice":
            if not isinstance(value, str) or value not in (self.choices or ()):
                raise ParamError(f"{name} must be one of {list(self.choices or ())}, got {value!r}")
            return value
        if self.type == "bool":
            if not isinstance(value, bool):
                raise ParamError(f"{name} must be true or false, got {value!r}")
            return value
        # numbers: bool is an int in Python, but never a valid number here
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ParamError(f"{name} must be a number, got {value!r}")
        if not math.isfinite(value):
            raise ParamError(f"{name} must be a finite number, got {value!r}")
        if self.type == "int":
            if float(value) != int(value):
                raise ParamError(f"{name} must be a whole number, got {value!r}")
            value = int(value)
        else:
            value = float(value)
        if self.min is not None and value < self.min:
            raise ParamError(f"{name} must be ≥ {self.min}, got {value!r}")
        if self.max is not None and value > self.max:
            raise ParamError(f"{name} must be ≤ {self.max}, got {value!r}")
        return value


def validate_params(schema: dict[str, Param], params: dict[str, Any] | None,
                    extra: dict[str, Param] | None = None) -> dict[str, Any]:
    """Validate a partial parameter dict against a schema; all-or-nothing.

    ``extra`` adds names that are allowed only here (e.g. ``episodes`` for ``evaluate``).
    Raises ParamError naming the first bad entry; returns only the given keys, coerced.
    """
    if params is None:
        return {}
    if not isinstance(params, dict):
        raise ParamError("params must be an object of name: value")
    allowed = {**schema, **(extra or {})}
    out = {}
    for name, value in params.items():
        if name not in allowed:
            raise ParamError(f"unknown parameter {name!r}; known: {sorted(allowed)}")
        out[name] = allowed[name].validate(name, value)
    return out


def defaults(schema: dict[str, Param]) -> dict[str, Any]:
    return {name: p.default for name, p in schema.items()}


#: Arguments every ``evaluate`` accepts besides the sim's own params.
EVAL_SEED = Param("int", 0, min=0, max=2**32 - 1, label="seed")


class Sim(ABC):
    """A live, seeded simulation driven one step at a time.

    Life cycle: ``models = cls.train(progress)`` (cached by the server between runs) →
    ``sim = cls(models)`` → ``sim.reset(params, seed)`` → ``sim.step()`` until ``sim.done``.
    All returned dicts are JSON-ready (plain floats/ints/str/lists; no numpy scalars).
    The env code never branches on the method's *name* in a way that scripts the outcome:
    methods differ only by the learned policy they plug in.
    """

    id: ClassVar[str]
    title: ClassVar[str]
    chapter: ClassVar[int]
    params: ClassVar[dict[str, Param]]
    #: every sim has "evaluate"; sims add their own (e.g. "train_d", "sample")
    commands: ClassVar[tuple[str, ...]] = ("evaluate",)
    #: commands after which the runner sends a fresh ``frame`` of ``state()``
    state_commands: ClassVar[tuple[str, ...]] = ()
    #: extra arguments ``evaluate`` accepts (besides the sim's params and ``seed``)
    evaluate_args: ClassVar[dict[str, Param]] = {
        "episodes": Param("int", 100, min=1, max=2000, label="episodes"),
    }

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

    # ---- episode ------------------------------------------------------------------------
    @abstractmethod
    def scene(self) -> dict:
        """Static geometry sent once in ``ready`` (road centre line, band width, ...)."""

    @abstractmethod
    def reset(self, params: dict[str, Any], seed: int) -> dict:
        """Start an episode with full, validated params (store them in ``self.p``);
        return the initial state. The same seed and params give the same frames."""

    def set_params(self, params: dict[str, Any]) -> None:
        """Apply validated params to the running episode (sliders move live)."""
        self.p.update(params)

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
    def command(self, name: str, args: dict[str, Any], progress: ProgressFn = no_progress) -> dict:
        """Run a command and return its ``result`` data. ``evaluate`` is dispatched here."""
        if name == "evaluate":
            return self.evaluate(**self.evaluate_arguments(args), progress=progress)
        raise CommandError(f"unknown command {name!r}; this sim knows {list(self.commands)}")

    def evaluate_arguments(self, args: dict[str, Any] | None) -> dict[str, Any]:
        """Validate ``evaluate``'s args: any sim param, the sim's evaluate args and ``seed``."""
        try:
            given = validate_params(self.params, args, {**self.evaluate_args, "seed": EVAL_SEED})
        except ParamError as e:
            raise CommandError(str(e)) from e
        out = {**defaults(self.params), **{k: p.default for k, p in self.evaluate_args.items()},
               "seed": 0}
        out.update(given)
        return out

    @abstractmethod
    def evaluate(self, *, progress: ProgressFn = no_progress, **kwargs: Any) -> dict:
        """Run many seeded episodes without streaming; return the metrics of SPEC §6."""
